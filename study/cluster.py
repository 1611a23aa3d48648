"""Running the study's trials on a Dask distributed cluster (``sher-teleop study --scheduler``).

A lab starts one scheduler (``dask scheduler``) and workers on its machines (``dask worker
tcp://<scheduler>:8786 --nworkers N --nthreads 1``), each with the same sher-teleop
installed (``pip install -e '.[cluster]'``). The client sends each trial's spec, a worker runs
it with the code it has, and the recording comes back with the result
(``study.runner.run_trial_shipped``), so the workers need no shared disk.

A trial is a pure function of its spec, so a cluster gives the results of a local run bit for
bit, provided every worker runs the same code and numerical libraries: ``connect`` compares a
fingerprint of both on every worker with the client's and refuses a cluster that differs.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

from common.errors import SherTeleopError

ROOT = Path(__file__).resolve().parent.parent
CODE = ("common", "sim", "bridge", "follower", "leader", "study")  # what a trial runs
LIBRARIES = ("numpy", "scipy", "pin", "clarabel", "msgpack")
CONNECT_TIMEOUT_S = 10.0


def code_fingerprint() -> str:
    """SHA-256 over the source and data files a trial runs, and the versions of the numerical
    libraries it uses: two processes with the same fingerprint compute the same trial."""
    digest = hashlib.sha256()
    for package in CODE:
        for path in sorted((ROOT / package).rglob("*")):
            if path.suffix in (".py", ".toml", ".urdf", ".json") and "__pycache__" not in path.parts:
                digest.update(str(path.relative_to(ROOT)).encode())
                digest.update(path.read_bytes())
    for name in LIBRARIES:
        try:
            digest.update(f"{name}=={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            digest.update(f"{name} missing".encode())
    return digest.hexdigest()


class StudyCluster:
    """A connected Dask client: how many workers it has, and trials mapped onto them."""

    def __init__(self, client: Any, address: str) -> None:
        self.client = client
        self.address = address
        self.workers = len(client.scheduler_info()["workers"])

    def map_as_completed(self, fn: Callable, items: Iterable) -> Iterator[tuple[Any, Any]]:
        """(item, fn(item)) for every item, in the order they finish."""
        from distributed import as_completed

        items = list(items)
        futures = self.client.map(fn, items, pure=False)
        item_of = {future.key: item for future, item in zip(futures, items)}
        for future, result in as_completed(futures, with_results=True):
            yield item_of[future.key], result

    def __enter__(self) -> StudyCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.client.close()


def connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> StudyCluster:
    """A client of the scheduler at ``address``, once at least one worker is there and every
    worker runs the client's code (``code_fingerprint``)."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise SherTeleopError(
            "--scheduler needs Dask distributed: pip install -e '.[cluster]' (on this PC and on every worker)."
        ) from exc
    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SherTeleopError(
            f"could not reach the Dask scheduler at {address!r} ({exc}); start one with `dask scheduler` "
            "and give its address as tcp://HOST:8786."
        ) from exc
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except TimeoutError as exc:
        client.close()
        raise SherTeleopError(
            f"the Dask scheduler at {address} has no worker after {timeout_s:g} s; start workers with "
            f"`dask worker {address} --nthreads 1`."
        ) from exc
    ours = code_fingerprint()
    theirs = client.run(code_fingerprint)
    different = sorted(worker for worker, fingerprint in theirs.items() if fingerprint != ours)
    if different:
        client.close()
        raise SherTeleopError(
            f"worker(s) {', '.join(different)} run other sher-teleop code or library versions than this PC: "
            "install the same commit and requirements on every worker (the study's results would differ)."
        )
    return StudyCluster(client, address)
