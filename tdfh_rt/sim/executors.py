"""Where batched simulations run: in this process, a local process pool or a Dask scheduler.

The work is cut into chunks that depend only on the number of runs, so every executor returns the
same results in the same order (``run_batches``). See docs/tuning.md for ``--executor``.
"""

from __future__ import annotations

from concurrent.futures import Future, ProcessPoolExecutor

from tdfh_rt.config import Config, ScenarioConfig
from tdfh_rt.sim.batch import RunSpec, simulate_batch


def _batch_task(task) -> list[dict]:
    """Picklable unit of work: (cfg, scenario, runs, duration, tail) -> results."""
    cfg, scenario, runs, duration, tail = task
    return simulate_batch(cfg, scenario, runs, duration=duration, tail=tail)


def chunks(items: list, size: int) -> list[list]:
    """Split into consecutive chunks of at most ``size``; depends only on len(items) and size, so the
    work units (and therefore the results) are the same on every executor."""
    if size < 1:
        raise ValueError("chunk size must be >= 1")
    return [items[i:i + size] for i in range(0, len(items), size)]


class LocalExecutor:
    """Runs tasks in this process (jobs = 1) or in a pool of ``jobs`` worker processes."""

    name = "local"

    def __init__(self, jobs: int = 1) -> None:
        self.jobs = max(1, int(jobs))
        self._pool = None
        if self.jobs > 1:
            self._pool = ProcessPoolExecutor(max_workers=self.jobs)

    def submit(self, fn, arg):
        if self._pool is None:
            fut: Future = Future()
            try:
                fut.set_result(fn(arg))
            except BaseException as e:  # delivered on .result(), as a pool would
                fut.set_exception(e)
            return fut
        return self._pool.submit(fn, arg)

    def map(self, fn, args) -> list:
        return [f.result() for f in [self.submit(fn, a) for a in args]]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DaskExecutor:
    """Runs tasks on a Dask distributed scheduler (optional extra ``tdfh-rt[cluster]``).

    ``address`` is the scheduler (``tcp://HOST:PORT``), or a ``distributed.Client`` to use as is.
    Task results are the same as with the local executor: the work units do not depend on the
    executor and every task is deterministic.
    """

    name = "dask"

    def __init__(self, address, timeout: float = 10.0) -> None:
        from distributed import Client  # lazy: optional extra tdfh-rt[cluster], only on dask://
        if isinstance(address, Client):
            self.client = address
            self._own = False
        else:
            self.client = Client(address, timeout=timeout, set_as_default=False)
            self._own = True

    def submit(self, fn, arg):
        return self.client.submit(fn, arg, pure=False)

    def map(self, fn, args) -> list:
        futs = [self.submit(fn, a) for a in args]
        return self.client.gather(futs)

    def close(self) -> None:
        if self._own:
            self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def parse_executor(spec: str) -> tuple[str, str | None]:
    """``local`` or ``dask://HOST:PORT`` -> (kind, tcp address). Raises ValueError with the reason."""
    if spec == "local":
        return "local", None
    if spec.startswith("dask://"):
        rest = spec[len("dask://"):]
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"--executor: '{spec}' (allowed: local or dask://HOST:PORT, "
                             "PORT in 1-65535)")
        return "dask", f"tcp://{host}:{int(port)}"
    raise ValueError(f"--executor: '{spec}' (allowed: local or dask://HOST:PORT)")


def make_executor(spec: str, jobs: int = 1):
    """Build the executor named by ``--executor``; ValueError for a bad spec or unreachable scheduler."""
    kind, address = parse_executor(spec)
    if kind == "local":
        return LocalExecutor(jobs)
    try:
        import distributed  # noqa: F401  # lazy: optional extra tdfh-rt[cluster], only on dask://
    except ImportError:
        raise ValueError("--executor dask://...: Dask distributed is not installed "
                         "(install the optional extra: pip install 'tdfh-rt[cluster]')") from None
    try:
        return DaskExecutor(address)
    except (OSError, TimeoutError) as e:
        raise ValueError(f"--executor: cannot reach the Dask scheduler at {address}: {e}") from None


def run_batches(executor, cfg: Config, scenario: ScenarioConfig, runs: list[RunSpec], *,
                chunk: int = 128, duration: float | None = None, tail: float = 30.0,
                progress=None) -> list[dict]:
    """Simulate ``runs`` in chunks of ``chunk`` on ``executor``; results keep the order of ``runs``."""
    parts = chunks(list(runs), chunk)
    futs = [executor.submit(_batch_task, (cfg, scenario, part, duration, tail)) for part in parts]
    out: list[dict] = []
    for part, f in zip(parts, futs):
        out.extend(f.result())
        if progress is not None:
            progress(len(part))
    return out
