"""Model configuration of the HAPT3D network (pydantic, loadable from configs/model/*.yaml)."""

from __future__ import annotations

import os
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

from orchard_yield.labels import CLASS_NAMES

SkipScheme = Literal["A", "B", "C", "D"]
InputFeatures = Literal["rgb", "geometry", "geometry+intensity"]


class PostprocessConfig(BaseModel):
    """HDBSCAN settings. Min cluster sizes left ``None`` are derived from the tile's voxel density: the
    median number of same-class voxels within ``*_radius_m`` of a voxel, times ``density_fraction``."""

    model_config = ConfigDict(extra="forbid")

    min_fruit: int | None = Field(None, ge=2)
    min_trunk: int | None = Field(None, ge=2)
    min_tree: int | None = Field(None, ge=2)
    fruit_radius_m: float = Field(0.035, gt=0)  # apple radius
    trunk_radius_m: float = Field(0.15, gt=0)
    tree_radius_m: float = Field(0.5, gt=0)
    density_fraction: float = Field(0.5, gt=0, le=1)
    min_size_floor: int = Field(5, ge=2)
    backend: Literal["auto", "hdbscan", "fast_hdbscan"] = "auto"
    inst_offset_scale: float = Field(
        1.0, ge=0, le=4, description="fruits (and trunks, unless trunk_offset_scale is set) are clustered on "
        "e = p + s*o; 0 clusters the positions alone (for offsets that did not train: measure on val tiles)")
    trunk_offset_scale: float | None = Field(None, ge=0, le=4, description="s for trunks; None: inst_offset_scale")
    tree_offset_scale: float = Field(1.0, ge=0, le=4, description="the same for the tree embedding")
    fruit_clustering: Literal["votes_and_embedding", "sphere_votes", "embedding"] = Field(
        "votes_and_embedding", description="fruit instances: 'sphere_votes' clusters each apple point's vote "
        "for its sphere centre (point level, postprocess.cluster_fruit_points); 'embedding' the voxels' p + s*o; "
        "'votes_and_embedding' splits where either splits (postprocess.refine_fruit_instances)")
    apple_logit_offset: float = Field(
        1.0, ge=-10, le=10, description="added to the apple logit at inference (after semantic_bias): the fruit "
        "operating point; > 0 labels more points apple, and the fruit verifier of the count stage rejects the "
        "false fruits this adds (measured on synth val: fruit F1 up on TLS/UGV/SFM, down on UAV)")
    fruit_vote_radius_m: float = Field(0.035, gt=0, le=0.2, description="radius the sphere votes assume")
    fruit_vote_fraction: float = Field(0.5, gt=0, le=1, description="minimum fruit cluster = this x the median "
                                       "number of apple points within the vote radius")


BatchNormMode = Literal["running", "tile", "tile-encoder"]
BATCHNORM_MODES: tuple[str, ...] = get_args(BatchNormMode)


class ModelConfig(BaseModel):
    """Architecture and input settings of HAPT3D. ``width`` scales every channel count."""

    model_config = ConfigDict(extra="forbid")

    name: str = "hapt3d"
    width: float = Field(1.0, gt=0, le=4)
    skip_scheme: SkipScheme = "D"
    stem_kernel: Literal[3, 5] = 5
    init_dim: int = 32
    planes: tuple[int, int, int, int, int, int, int, int] = (32, 64, 128, 256, 128, 128, 96, 96)
    in_channels: int = 3
    input_features: InputFeatures = Field(
        "rgb", description="what the 3 input channels per voxel hold: 'rgb' mean colour in [0, 1]; "
        "'geometry+intensity' [normalised LiDAR intensity, intensity-present flag, 1] (a cloud without "
        "intensity gives [0, 0, 1]); 'geometry' [0, 0, 1] (occupancy only). Three channels for all, so "
        "that the shipped colour weights initialise a colourless model (nn.preprocess.point_features)")
    num_classes: int = Field(len(CLASS_NAMES), ge=2)
    class_names: tuple[str, ...] = CLASS_NAMES
    bn_momentum: float = 0.1
    voxel_size: float = Field(0.01, gt=0, description="voxel edge in metres")
    ground_percentile: float = Field(2.0, ge=0, le=50, description="robust ground z at inference")
    var_inst: float = Field(0.01, gt=0, description="soft-mask variance of fruit instances (and of trunks "
                            "unless var_trunk is set), normalised units")
    var_trunk: float | None = Field(None, gt=0, description="soft-mask variance of trunks; None: var_inst "
                                    "(the reference uses one value for both)")
    var_tree: float = Field(0.5, gt=0)
    semantic_bias: tuple[float, ...] | None = Field(
        None, description="added to the semantic logits at inference (one per class, void first); a "
        "class-weighted loss inflates rare classes by log w_k, and -tau*log(w_k) takes that back")
    batchnorm: BatchNormMode = Field(
        "running", description="BatchNorm statistics at inference: 'running' those accumulated in training; "
        "'tile' each tile's own in every layer, 'tile-encoder' in the encoder only, the decoders keeping the "
        "running ones (nn.sparse.tile_batchnorm; docs/model-card.md, 'Test-time normalisation')")
    postprocess: PostprocessConfig = PostprocessConfig()

    @field_validator("class_names")
    @classmethod
    def _names(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(v)

    @field_validator("semantic_bias")
    @classmethod
    def _bias(cls, v: tuple[float, ...] | None, info) -> tuple[float, ...] | None:
        n = info.data.get("num_classes", len(CLASS_NAMES))
        if v is not None and len(v) != n:
            raise ValueError(f"semantic_bias needs {n} numbers (one per class, void first), got {len(v)}")
        return None if v is None else tuple(float(x) for x in v)

    def channels(self, c: int) -> int:
        """Width-scaled channel count (multiple of 4, at least 4; exact at width 1)."""
        if self.width == 1.0:
            return c
        return max(4, int(round(c * self.width / 4)) * 4)


def load_model_config(path: str | os.PathLike) -> ModelConfig:
    """Read a ModelConfig from YAML; one clear InputError on a missing or invalid file."""
    from orchard_yield.runtime.yamlfiles import load_yaml_model

    return load_yaml_model(path, ModelConfig, "model config", "pass a file such as configs/model/hapt3d_cpu.yaml")
