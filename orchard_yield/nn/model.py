"""HAPT3D: a MinkUNet14A encoder with semantic, tree and fruit/trunk decoders (hapt3d-facts.md)."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from orchard_yield.nn.config import ModelConfig
from orchard_yield.nn.sparse import (
    KernelMapCache,
    SparseBatchNorm,
    SparseConv,
    SparseConvTranspose,
    SparseReLU,
    SparseTensor,
    cat,
)


class ConvBNReLU(nn.Sequential):
    def __init__(self, conv: nn.Module, c_out: int, momentum: float) -> None:
        super().__init__(conv, SparseBatchNorm(c_out, momentum=momentum), SparseReLU())


class BasicBlock(nn.Module):
    """conv3-BN-ReLU-conv3-BN + residual (1x1x1 conv + BN when widths differ), ReLU."""

    def __init__(self, c_in: int, c_out: int, momentum: float) -> None:
        super().__init__()
        self.conv1 = SparseConv(c_in, c_out, 3)
        self.bn1 = SparseBatchNorm(c_out, momentum=momentum)
        self.conv2 = SparseConv(c_out, c_out, 3)
        self.bn2 = SparseBatchNorm(c_out, momentum=momentum)
        self.relu = SparseReLU()
        self.downsample = (
            nn.Sequential(SparseConv(c_in, c_out, 1), SparseBatchNorm(c_out, momentum=momentum))
            if c_in != c_out
            else None
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        res = self.downsample(x) if self.downsample is not None else x
        return out.replace(torch.relu_(out.feats + res.feats))


class Encoder(nn.Module):
    """Stem (stride 1) and four [conv k2 s2 + BN + ReLU, BasicBlock] stages (strides 2, 4, 8, 16)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        ch, m = cfg.channels, cfg.bn_momentum
        init = ch(cfg.init_dim)
        self.stem = ConvBNReLU(SparseConv(cfg.in_channels, init, cfg.stem_kernel), init, m)
        downs, blocks = [], []
        c = init
        for i in range(4):
            p = ch(cfg.planes[i])
            downs.append(ConvBNReLU(SparseConv(c, c, 2, stride=2), c, m))
            blocks.append(BasicBlock(c, p, m))
            c = p
        self.downs = nn.ModuleList(downs)
        self.blocks = nn.ModuleList(blocks)
        self.skip_widths = [init] + [ch(cfg.planes[i]) for i in range(3)]  # strides 1, 2, 4, 8
        self.out_width = c

    def forward(self, x: SparseTensor) -> tuple[list[SparseTensor], SparseTensor]:
        p1 = self.stem(x)
        skips = [p1]
        y = p1
        for down, block in zip(self.downs, self.blocks):
            y = block(down(y))
            skips.append(y)
        return skips[:4], skips[4]  # [stride 1, 2, 4, 8], bottleneck (stride 16)


# Which tensors each decoder concatenates after its own "up" feature, per skip scheme.
_FUSION = {
    "A": {"sem": (), "tree": (), "inst": ()},
    "B": {"sem": ("enc",), "tree": ("sem",), "inst": ("tree",)},
    "C": {"sem": ("enc",), "tree": ("enc",), "inst": ("enc",)},
    "D": {"sem": ("enc",), "tree": ("enc", "sem"), "inst": ("enc", "tree")},
}


class Decoder(nn.Module):
    """Four levels of [transposed conv k2 s2 + BN + ReLU = "up", concatenation, BasicBlock]."""

    def __init__(
        self, cfg: ModelConfig, enc: Encoder, fusion: tuple[str, ...], sibling_ups: list[int]
    ) -> None:
        super().__init__()
        ch, m = cfg.channels, cfg.bn_momentum
        self.fusion = fusion
        ups, blocks = [], []
        c = enc.out_width
        self.up_widths = []
        for k in range(4):
            p = ch(cfg.planes[4 + k])
            ups.append(ConvBNReLU(SparseConvTranspose(c, p), p, m))
            c_in = p
            for f in fusion:
                c_in += enc.skip_widths[3 - k] if f == "enc" else sibling_ups[k]
            blocks.append(BasicBlock(c_in, p, m))
            self.up_widths.append(p)
            c = p
        self.ups = nn.ModuleList(ups)
        self.blocks = nn.ModuleList(blocks)

    def level_up(self, k: int, y: SparseTensor) -> SparseTensor:
        return self.ups[k](y)

    def level_block(self, k: int, up: SparseTensor, enc_skip: SparseTensor, sibling: dict) -> SparseTensor:
        parts = [up] + [enc_skip if f == "enc" else sibling[f] for f in self.fusion]
        return self.blocks[k](cat(*parts) if len(parts) > 1 else up)


class HAPT3D(nn.Module):
    """``forward(batch)`` -> per-voxel ``semantic_logits`` (V, C), ``tree_offsets``/``inst_offsets`` (V, 3)
    (tanh), and embeddings ``tree_embed``/``inst_embed`` = normalised position + offset.

    ``batch`` is a :class:`~orchard_yield.nn.preprocess.TileBatch` or any object/dict with ``coords``
    (V, 3) int, ``feats`` (V, C_in) and ``positions`` (V, 3); its kernel maps are cached on it when it has a
    ``kernel_maps`` attribute."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        fus = _FUSION[cfg.skip_scheme]
        ups = [cfg.channels(cfg.planes[4 + k]) for k in range(4)]
        self.sem_decoder = Decoder(cfg, self.encoder, fus["sem"], ups)
        self.tree_decoder = Decoder(cfg, self.encoder, fus["tree"], ups)
        self.inst_decoder = Decoder(cfg, self.encoder, fus["inst"], ups)
        c_last = ups[-1]
        self.sem_head = nn.Linear(c_last, cfg.num_classes)  # 1x1x1 conv with bias
        self.tree_head = nn.Linear(c_last, 3)
        self.inst_head = nn.Linear(c_last, 3)
        self._init_weights()
        for name, mod in self.named_modules():  # for batchnorm "tile-encoder" (nn.sparse.tile_batchnorm)
            if isinstance(mod, SparseBatchNorm):
                mod.in_encoder = name.startswith("encoder.")

    def _init_weights(self) -> None:
        for mod in self.modules():
            if isinstance(mod, nn.BatchNorm1d):
                nn.init.ones_(mod.weight)
                nn.init.zeros_(mod.bias)

    @staticmethod
    def _get(batch: Any, name: str) -> Any:
        return batch[name] if isinstance(batch, dict) else getattr(batch, name)

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        p = next(self.parameters())
        coords = torch.as_tensor(self._get(batch, "coords")).to(p.device)
        feats = torch.as_tensor(self._get(batch, "feats")).to(device=p.device, dtype=p.dtype)
        pos = torch.as_tensor(self._get(batch, "positions")).to(device=p.device, dtype=p.dtype)
        cache = (
            getattr(batch, "kernel_maps", None) if not isinstance(batch, dict) else batch.get("kernel_maps")
        )
        if (
            not isinstance(cache, KernelMapCache)
            or cache.device != p.device
            or cache.sets[1].n != len(coords)
        ):
            cache = KernelMapCache(coords)
            if not isinstance(batch, dict) and hasattr(batch, "kernel_maps"):
                batch.kernel_maps = cache
        x = SparseTensor(feats, 1, cache)
        skips, y = self.encoder(x)
        s = t = i = y
        for k in range(4):
            su = self.sem_decoder.level_up(k, s)
            tu = self.tree_decoder.level_up(k, t)
            iu = self.inst_decoder.level_up(k, i)
            enc = skips[3 - k]
            s = self.sem_decoder.level_block(k, su, enc, {})
            t = self.tree_decoder.level_block(k, tu, enc, {"sem": su})
            i = self.inst_decoder.level_block(k, iu, enc, {"tree": tu})
        logits = self.sem_head(s.feats)
        to = torch.tanh(self.tree_head(t.feats))
        io = torch.tanh(self.inst_head(i.feats))
        return {
            "semantic_logits": logits,
            "tree_offsets": to,
            "inst_offsets": io,
            "tree_embed": pos + to,
            "inst_embed": pos + io,
        }


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
