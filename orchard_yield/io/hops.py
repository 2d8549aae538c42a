"""The HOPS data-set layout: ``<root>/{train,val,test}/<SENSOR>/*.ply``.

Vertex properties: x, y, z, red, green, blue and the scalar fields ``semantic``, ``instance``,
``semantic_h``, ``instance_h`` stored as double. Raw semantic ids 2..6 (ground, canopy, apple,
trunk, pole), everything else void. Ids can exceed 255 and stay int32 here."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from orchard_yield.cloud import PointCloud
from orchard_yield.errors import InputError
from orchard_yield.labels import hops_raw_to_train, train_to_hops_raw

SPLITS = ("train", "val", "test")
SENSORS = ("TLS", "UAV", "UGV", "SFM")
HOPS_FIELDS = ("semantic", "instance", "semantic_h", "instance_h")


def list_tiles(root: str | os.PathLike, split: str, sensors: list[str] | None = None) -> list[tuple[str, Path]]:
    """(sensor, path) of every tile of a split, sorted; sensors matched case-insensitively."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"data root {root} does not exist", "pass a HOPS-layout folder (<root>/<split>/<SENSOR>/*.ply)")
    split_dir = root / split
    if not split_dir.is_dir():
        raise InputError(f"{root} has no '{split}' split folder", "expected <root>/{train,val,test}/<SENSOR>/*.ply")
    want = {s.upper() for s in sensors} if sensors else None
    out = []
    for sdir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        if want is not None and sdir.name.upper() not in want:
            continue
        out += [(sdir.name.upper(), p) for p in sorted(sdir.glob("*.ply"))]
    if not out:
        what = f"sensor(s) {', '.join(sorted(want))}" if want else "any sensor"
        raise InputError(f"{split_dir} holds no .ply tiles for {what}", "check the data root and --sensor")
    return out


def read_tile(path: str | os.PathLike) -> PointCloud:
    """Load a HOPS tile in file order with training labels.

    Fields: ``semantic`` (training ids 0..5), ``instance`` (fruit/trunk id, 0 none), ``tree``
    (tree id from ``instance_h``, 0 none), ``semantic_raw`` (the file's raw ids), and ``intensity``
    (float) when the file has it. A tile without red/green/blue reads with ``rgb`` None."""
    from orchard_yield.io import read_cloud

    cloud = read_cloud(path)
    missing = [f for f in ("semantic", "instance", "instance_h") if f not in cloud.fields]
    if missing:
        raise InputError(
            f"{path} lacks the HOPS label field(s) {', '.join(missing)}",
            "a HOPS tile has semantic, instance, semantic_h and instance_h",
        )
    raw = cloud.fields["semantic"]
    sem = hops_raw_to_train(raw)
    inst = np.rint(cloud.fields["instance"]).astype(np.int32)
    tree = np.rint(cloud.fields["instance_h"]).astype(np.int32)
    inst = np.where(np.isin(sem, (3, 4)), inst, 0).astype(np.int32)
    tree = np.where(np.isin(sem, (3, 4)), tree, 0).astype(np.int32)
    fields = {"semantic": sem, "instance": inst, "tree": tree, "semantic_raw": np.rint(raw).astype(np.int32)}
    if "intensity" in cloud.fields:
        fields["intensity"] = np.asarray(cloud.fields["intensity"], dtype=np.float32)
    return PointCloud(cloud.xyz, cloud.offset, cloud.rgb, fields)


def write_tile(path: str | os.PathLike, cloud: PointCloud, color: bool = True) -> None:
    """Write a tile exactly in the HOPS layout from a cloud with training-id fields
    ``semantic``, ``instance`` and ``tree`` (float xyz, uchar rgb, four double label fields), plus
    a float ``intensity`` after the labels when the cloud has one; ``color=False`` leaves out rgb."""
    from orchard_yield.io.ply import write_ply

    for f in ("semantic", "instance", "tree"):
        if f not in cloud.fields:
            raise InputError(f"cannot write a HOPS tile without a '{f}' field")
    sem = cloud.fields["semantic"]
    raw = train_to_hops_raw(sem)
    is_tree = np.isin(sem, (3, 4))
    fields = {
        "semantic": raw,
        "instance": np.where(is_tree, cloud.fields["instance"], 0).astype(np.int32),
        "semantic_h": np.where(is_tree, 2, 1).astype(np.int32),
        "instance_h": np.where(is_tree, cloud.fields["tree"], 0).astype(np.int32),
    }
    names = list(HOPS_FIELDS)
    if "intensity" in cloud.fields:
        fields["intensity"] = np.asarray(cloud.fields["intensity"], dtype=np.float32)
        names.append("intensity")
    rgb = (cloud.rgb if cloud.rgb is not None else cloud.colors) if color else None
    out = PointCloud(cloud.xyz, cloud.offset, rgb, fields)
    write_ply(path, out, coord_dtype="f4", field_dtypes={k: "f8" for k in HOPS_FIELDS}, fields=names)
