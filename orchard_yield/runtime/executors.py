"""Where units of work run: in this process, in local worker processes, or on a Dask cluster.

A stage that fans out (segment's tiles, a batch's units) takes any ``concurrent.futures.Executor``;
``dask_client`` turns ``--dask local:N`` or a scheduler address into one (``client.get_executor()``)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from orchard_yield.errors import InputError


@contextlib.contextmanager
def dask_client(dask: str | None) -> Iterator[Any]:
    """A concurrent.futures-compatible executor on a Dask cluster (``local:N`` or a scheduler address)."""
    if not dask:
        yield None
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--dask needs the 'distributed' package", "pip install 'dask[distributed]'") from None
    cluster = None
    if dask.startswith("local:"):
        try:
            n = int(dask.split(":", 1)[1])
        except ValueError:
            raise InputError(f"--dask {dask}: expected local:N with N workers") from None
        if not 1 <= n <= 256:
            raise InputError(f"--dask {dask}: N must be between 1 and 256")
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)  # fmt: skip
        client = Client(cluster)
    else:
        try:
            client = Client(dask, timeout="10s")
        except OSError as exc:
            raise InputError(f"cannot reach the Dask scheduler at {dask} ({exc})", "check --dask ADDRESS") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
