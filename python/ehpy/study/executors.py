"""Where chunks run: here (:class:`LocalExecutor`) or on a Dask cluster (:class:`DaskExecutor`),
with the same numbers either way."""

from __future__ import annotations

from collections.abc import Generator, Sequence
from typing import Any, Callable

from ..errors import ScenarioError
from . import chunks

__all__ = ["DaskExecutor", "LocalExecutor", "executor"]

# a chunk's arguments before ``threads`` and ``progress``: the scenario texts, keys, values,
# seeds, first sample, whether to keep trajectories and which signals (see chunks.run_chunk)
Job = tuple


class LocalExecutor:
    """Chunks one after the other in this process, each on ``threads`` threads of the core."""

    def __init__(self, threads: int | None):
        self.threads = threads

    def results(self, jobs: Sequence[Job], report: Callable[[int], None] | None) -> Generator[dict[str, Any], None, None]:
        for job in jobs:
            yield chunks.run_chunk(*job, self.threads, report)

    def one(self, job: Job, report: Callable[[int], None] | None) -> dict[str, Any]:
        return chunks.run_chunk(*job, self.threads, report)


class DaskExecutor:
    """Chunks as tasks on a Dask cluster, results as they complete (each released once used);
    on any exception (Ctrl-C too) the tasks still pending are cancelled."""

    def __init__(self, client: Any, threads: int | None):
        self.client, self.threads = client, threads

    def results(self, jobs: Sequence[Job], report: Callable[[int], None] | None) -> Generator[dict[str, Any], None, None]:
        from distributed import as_completed
        futures = []
        try:
            for job in jobs:
                futures.append(self.client.submit(chunks.run_chunk, *job, self.threads, pure=False))
            for fut in as_completed(futures):
                yield fut.result()
                fut.release()
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def one(self, job: Job, report: Callable[[int], None] | None) -> dict[str, Any]:
        return self.client.submit(chunks.run_chunk, *job, self.threads, pure=False).result()


def executor(client: Any, threads: int | None) -> LocalExecutor | DaskExecutor:
    return LocalExecutor(threads) if client is None else DaskExecutor(client, threads)


def _get_client(client: Any) -> tuple[Any, bool]:
    """(a distributed.Client or None, whether this call opened it) for a client or an address."""
    if client is None:
        return None, False
    if isinstance(client, str):
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler", "", client, "needs dask[distributed]: pip install 'ehpy[dask]'") \
                from None
        try:
            return Client(client, timeout="10s"), True
        except (OSError, TimeoutError, ValueError) as e:  # ValueError: not an address
            raise ScenarioError("--scheduler", "", client, f"cannot connect: {e} (give HOST:PORT, e.g. "
                                "tcp://127.0.0.1:8786)") from None
    return client, False
