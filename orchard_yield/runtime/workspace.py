"""Workspace folder and the resumable stage runtime.

Layout (see docs/workspace.md)::

    WS/
      workspace.json          created-by, version
      .lock                   held while a command runs (pid, host, command)
      logs/<stage>.jsonl      one JSON event per line: start, unit, done, error, timings
      <stage>/                final outputs of a stage
      <stage>/manifest.json   written LAST: inputs (hashes), resolved options, code version,
                              outputs (hashes, sizes), counts, timings
      <stage>/.work/<key>/    per-unit results of an unfinished run (removed when done)

A stage is up to date when its manifest's key (hash of stage name, code version, input hashes
and options) equals the key of the current call and its outputs are intact. A changed option
or input changes the key; since later stages take earlier stages' outputs as inputs, they rerun
only if those outputs' bytes changed (as OpenDroneMap diffs its options to find where to restart).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orchard_yield import __version__
from orchard_yield.errors import InputError, OrchardError, WorkspaceLockedError
from orchard_yield.runtime.files import (
    _json_default,
    atomic_write_json,
    hash_file,
    hash_json,
    remove_stray_temporaries,
)

WORKSPACE_FORMAT = 1


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Workspace:
    """One orchard block's folder of stage outputs, logs and manifests."""

    def __init__(self, root: str | os.PathLike, create: bool = True) -> None:
        self.root = Path(root).expanduser().absolute()
        if self.root.exists() and not self.root.is_dir():
            raise InputError(f"workspace {self.root} exists and is not a folder", "pass a folder path with -w")
        if not self.root.exists():
            if not create:
                raise InputError(f"workspace {self.root} does not exist", "run an earlier stage first or check -w")
            self.root.mkdir(parents=True)
        meta = self.root / "workspace.json"
        if meta.exists():
            try:
                info = json.loads(meta.read_text())
                fmt = int(info.get("format", 0))
            except (ValueError, TypeError, AttributeError):
                raise InputError(f"{meta} is not valid JSON", "restore it or delete it to re-create it") from None
            if fmt > WORKSPACE_FORMAT:
                raise InputError(f"workspace {self.root} was written by a newer orchard-yield (format {fmt})")
        elif create:
            atomic_write_json(meta, {"format": WORKSPACE_FORMAT, "created": _now(), "created_by": __version__})
        self._hash_cache: dict[str, Any] | None = None

    # ------------------------------------------------------------------ paths
    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    @property
    def logs_dir(self) -> Path:
        d = self.root / "logs"
        d.mkdir(exist_ok=True)
        return d

    def manifest_path(self, stage: str) -> Path:
        return self.stage_dir(stage) / "manifest.json"

    def manifest(self, stage: str) -> dict[str, Any] | None:
        """The stage's manifest, or None when the stage has not completed."""
        p = self.manifest_path(stage)
        if not p.exists():
            return None
        try:
            m = json.loads(p.read_text())
        except (OSError, ValueError):
            return None  # a hand-edited or damaged manifest means: not done
        if not isinstance(m, dict) or m.get("stage") != stage or not isinstance(m.get("outputs"), dict):
            return None
        if m.get("checksum") != manifest_checksum(m):
            return None  # edited by hand (or by another tool): never trust it, redo the stage
        return m

    def require(self, stage: str, what: str = "") -> dict[str, Any]:
        """The manifest of a completed earlier stage, or a clear error."""
        m = self.manifest(stage)
        if m is None:
            if self.manifest_path(stage).exists():
                raise InputError(
                    f"the '{stage}' manifest in {self.root} is damaged or was edited by hand{what}",
                    f"rerun `orchard-yield {stage}` to redo that stage",
                )
            raise InputError(
                f"workspace {self.root} has no finished '{stage}' stage{what}",
                f"run `orchard-yield {stage}` first",
            )
        return m

    def output(self, stage: str, name: str) -> Path:
        m = self.require(stage)
        if name not in m["outputs"]:
            raise InputError(f"stage '{stage}' in {self.root} has no output '{name}'", f"rerun `orchard-yield {stage}`")
        return self.root / m["outputs"][name]["path"]

    # ------------------------------------------------------------------ logs
    def log(self, stage: str, event: str, **fields: Any) -> None:
        rec = {"time": _now(), "stage": stage, "event": event, "pid": os.getpid(), **fields}
        line = json.dumps(rec, default=str, sort_keys=True) + "\n"
        with open(self.logs_dir / f"{stage}.jsonl", "a", encoding="utf-8") as fh:
            fh.write(line)

    # ------------------------------------------------------------------ hashing
    def file_hash(self, path: Path) -> str:
        """Content hash, cached by (path, size, mtime) in ``.cache/hashes.json``."""
        path = Path(path).absolute()
        st = path.stat()
        key = f"{path}|{st.st_size}|{st.st_mtime_ns}"
        cache_file = self.root / ".cache" / "hashes.json"
        if self._hash_cache is None:
            try:
                self._hash_cache = json.loads(cache_file.read_text())
            except (OSError, ValueError):
                self._hash_cache = {}
        h = self._hash_cache.get(key)
        if h is None:
            h = hash_file(path)
            self._hash_cache[key] = h
            with contextlib.suppress(OSError):
                cache_file.parent.mkdir(exist_ok=True)
                atomic_write_json(cache_file, self._hash_cache)
        return h

    # ------------------------------------------------------------------ lock
    @contextlib.contextmanager
    def lock(self, command: str = "") -> Iterator[None]:
        """Hold the workspace lock (re-entrant within a process; a dead holder's lock is taken over)."""
        key = str(self.root)
        if _HELD.get(key):
            _HELD[key] += 1
            try:
                yield
            finally:
                _HELD[key] -= 1
            return
        path = self.root / ".lock"
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": _now(),
              "command": command or " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))}  # fmt: skip
        for _ in range(3):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    other = json.loads(path.read_text())
                    pid, host = int(other["pid"]), str(other["host"])
                except (OSError, ValueError, KeyError, TypeError):
                    other, pid, host = {}, -1, socket.gethostname()
                if host == socket.gethostname() and (pid <= 0 or pid == os.getpid() or not _pid_alive(pid)):
                    with contextlib.suppress(FileNotFoundError):
                        path.unlink()  # stale lock of a dead process (or of this process's earlier life)
                    continue
                raise WorkspaceLockedError(
                    f"workspace {self.root} is in use by process {pid} on {host} "
                    f"(`{other.get('command', '?')}`, since {other.get('started', '?')})",
                    "wait for it to finish or stop it, then rerun",
                ) from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            break
        else:
            raise WorkspaceLockedError(f"could not take the lock of workspace {self.root}")
        _HELD[key] = 1
        try:
            yield
        finally:
            _HELD.pop(key, None)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()


_HELD: dict[str, int] = {}  # workspace root → lock depth held by this process


# ============================================================================ stage runtime
@dataclass
class Plan:
    """Whether a stage would run, and why."""

    stage: str
    run: bool
    reason: str
    key: str


@dataclass
class StageRun:
    """What a stage body gets: where to write, its options, and unit bookkeeping."""

    ws: Workspace
    stage: str
    key: str
    options: dict[str, Any]
    inputs: dict[str, list[Path]]
    counts: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def dir(self) -> Path:
        d = self.ws.stage_dir(self.stage)
        d.mkdir(parents=True, exist_ok=True)
        return d

    @property
    def work(self) -> Path:
        """Scratch folder of this key's run; unit results here survive an interruption."""
        d = self.dir / ".work" / self.key[:16]
        d.mkdir(parents=True, exist_ok=True)
        return d

    def unit_path(self, unit: str, suffix: str = ".npz") -> Path:
        d = self.work / "units"
        d.mkdir(exist_ok=True)
        return d / f"{unit}{suffix}"

    def log(self, event: str, **fields: Any) -> None:
        self.ws.log(self.stage, event, key=self.key[:16], **fields)

    @contextlib.contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] = self.timings.get(phase, 0.0) + time.perf_counter() - t0


def _as_paths(v: Path | str | list | tuple) -> list[Path]:
    if isinstance(v, list | tuple):
        return [Path(p) for p in v]
    return [Path(v)]


def _hash_inputs(ws: Workspace, inputs: dict[str, list[Path]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for name, paths in sorted(inputs.items()):
        recs = []
        for p in paths:
            if not p.exists():
                raise InputError(f"input {p} does not exist", "check the path")
            if p.is_dir():
                raise InputError(f"input {p} is a folder; expected a file")
            recs.append({"path": str(p.absolute()), "hash": ws.file_hash(p), "size": p.stat().st_size})
        out[name] = recs
    return out


def manifest_checksum(m: dict[str, Any]) -> str:
    """Hash of a manifest's content without its ``checksum`` field: a hand edit makes the stage rerun."""
    rest = {k: v for k, v in m.items() if k != "checksum"}
    return hash_json(json.loads(json.dumps(rest, default=_json_default)))  # as read back from the file


def _outputs_intact(ws: Workspace, m: dict[str, Any]) -> bool:
    try:
        return all(hash_file(ws.root / r["path"]) == r["hash"] for r in m["outputs"].values())
    except (OSError, KeyError, TypeError):
        return False


def stage_key(stage: str, code_version: str, input_hashes: dict[str, Any], options: dict[str, Any]) -> str:
    ins = {k: [r["hash"] for r in v] for k, v in input_hashes.items()}
    return hash_json({"stage": stage, "code": code_version, "inputs": ins, "options": options})


def _diff_options(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    new = json.loads(json.dumps(new, default=_json_default))  # as the manifest holds it: a tuple is a list there
    diffs = []
    for k in sorted(set(old) | set(new)):
        if old.get(k) != new.get(k):
            diffs.append(f"{k} {old.get(k)!r} → {new.get(k)!r}")
    return diffs


def plan_stage(
    ws: Workspace, stage: str, inputs: dict[str, list[Path]], options: dict[str, Any], code_version: str,
    force: bool = False,
) -> tuple[Plan, dict[str, Any]]:  # fmt: skip
    """Decide whether ``stage`` must run, with the reason (used by --dry-run)."""
    hashes = _hash_inputs(ws, inputs)
    key = stage_key(stage, code_version, hashes, options)
    m = ws.manifest(stage)
    if force:
        return Plan(stage, True, "forced (--force)", key), hashes
    if m is None:
        why = "never run" if not ws.manifest_path(stage).exists() else "manifest unreadable or edited; redoing"
        if (ws.stage_dir(stage) / ".work").exists():
            why = "resuming an interrupted run"
        return Plan(stage, True, why, key), hashes
    if m.get("key") != key:
        reasons = []
        if m.get("code_version") != code_version:
            reasons.append(f"code version {m.get('code_version')} → {code_version}")
        diffs = _diff_options(m.get("options", {}), options)
        if diffs:
            reasons.append("options changed: " + ", ".join(diffs))
        old_in = {k: [r.get("hash") for r in v] for k, v in m.get("inputs", {}).items()}
        new_in = {k: [r["hash"] for r in v] for k, v in hashes.items()}
        changed = [k for k in sorted(set(old_in) | set(new_in)) if old_in.get(k) != new_in.get(k)]
        if changed:
            reasons.append("inputs changed: " + ", ".join(changed))
        return Plan(stage, True, "; ".join(reasons) or "settings changed", key), hashes
    for name, rec in m["outputs"].items():
        p = ws.root / rec["path"]
        if not p.exists():
            return Plan(stage, True, f"output {name} is missing", key), hashes
        if p.stat().st_size != rec.get("size"):
            return Plan(stage, True, f"output {name} was changed", key), hashes
    return Plan(stage, False, "up to date", key), hashes


def run_stage(
    ws: Workspace,
    stage: str,
    inputs: dict[str, Path | list[Path]],
    options: dict[str, Any],
    body: Callable[[StageRun], dict[str, Path]],
    code_version: str = "1",
    force: bool = False,
    dry_run: bool = False,
    quiet: bool = False,
) -> Plan:
    """Run ``body`` unless the stage is up to date; write the manifest last.

    ``body`` writes its outputs atomically under ``run.dir`` and returns {name: path}."""
    from orchard_yield.runtime.progress import info

    ins = {k: _as_paths(v) for k, v in inputs.items()}
    with ws.lock(f"orchard-yield {stage}"):
        plan, hashes = plan_stage(ws, stage, ins, options, code_version, force)
        if dry_run:
            info(f"[bold]{stage}[/]: {'would run' if plan.run else 'would skip'} — {plan.reason}")
            return plan
        if not plan.run:
            if not quiet:
                info(f"[green]{stage}[/]: up to date")
            ws.log(stage, "skip", reason=plan.reason)
            return plan
        if not quiet:
            info(f"[bold]{stage}[/]: running — {plan.reason}")
        run = StageRun(ws, stage, plan.key, options, ins)
        # a different key's leftovers (changed options) are stale: drop them
        wroot = ws.stage_dir(stage) / ".work"
        if wroot.exists():
            for d in wroot.iterdir():
                if d.name != plan.key[:16]:
                    shutil.rmtree(d, ignore_errors=True)
        remove_stray_temporaries(ws.stage_dir(stage))
        old = ws.manifest_path(stage)
        previous = ws.manifest(stage)
        if old.exists():
            old.unlink()  # outputs are about to change: never leave a manifest describing other bytes
        t0 = time.perf_counter()
        try:
            ws.log(stage, "start", key=plan.key[:16], reason=plan.reason, options=options)
            outputs = body(run)
        except Exception as exc:
            # a failed run (bad input, full disk) leaves the workspace as it was: the previous
            # manifest comes back if, and only if, every output it lists still has its bytes
            if previous is not None and _outputs_intact(ws, previous):
                with contextlib.suppress(OSError):
                    atomic_write_json(old, previous)
            with contextlib.suppress(OSError):
                err = str(exc) if isinstance(exc, OrchardError) else repr(exc)
                ws.log(stage, "error", error=err, kind=type(exc).__name__)
            raise
        total = time.perf_counter() - t0
        run.timings["total"] = total
        outs = {}
        for name, p in sorted(outputs.items()):
            p = Path(p)
            outs[name] = {"path": str(p.absolute().relative_to(ws.root)), "hash": hash_file(p), "size": p.stat().st_size}
        manifest = {
            "stage": stage,
            "key": plan.key,
            "code_version": code_version,
            "orchard_yield": __version__,
            "inputs": hashes,
            "options": options,
            "outputs": outs,
            "counts": run.counts,
            "timings": {k: round(v, 4) for k, v in run.timings.items()},
            "extra": run.extra,
            "finished": _now(),
        }
        manifest["checksum"] = manifest_checksum(manifest)
        atomic_write_json(ws.manifest_path(stage), manifest)
        shutil.rmtree(wroot, ignore_errors=True)
        with contextlib.suppress(OSError):  # the stage is complete even if its log line cannot be written
            ws.log(stage, "done", seconds=round(total, 3), counts=run.counts, timings=run.timings)
        if not quiet:
            info(f"[green]{stage}[/]: done in {total:.1f} s")
        return plan
