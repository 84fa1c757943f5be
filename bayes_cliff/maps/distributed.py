"""The streamed fit (:mod:`.stream`) on Dask workers: gather tasks per file, EM tasks per block of cells.

The plan (cells, blocks) and each block's key depend only on the data and the settings, never on the workers, so
a Dask fit gives the same map as the single-process one (the same blocks run the same programs). The map is
assembled on the client only after every task succeeded: a failed fit leaves no partial map. A task whose worker
dies is retried on another worker (``retries``); if it keeps killing workers the fit stops with
:class:`WorkerError`. ``dask.distributed`` is an optional dependency (``pip install 'bayes-cliff[dask]'``).
"""

from __future__ import annotations

import contextlib
import os
import uuid
from functools import partial

from bayes_cliff.errors import BayesCliffError, SettingsError
from bayes_cliff.maps.stream import BLOCK_OBS, CHUNK_ROWS, fit_stream, serial_map

#: times a task is retried after its worker died
RETRIES = 2


class WorkerError(BayesCliffError):
    """A Dask task failed for a reason outside the data (its worker died, the cluster went away)."""


def _distributed():
    try:
        import distributed
    except ImportError:
        raise SettingsError("Dask is not installed: pip install 'bayes-cliff[dask]' (dask[distributed])") from None
    return distributed


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client``: to the scheduler at ``scheduler``, or to a new ``LocalCluster`` of ``workers``
    single-threaded worker processes (default: one per core), closed afterwards."""
    distributed = _distributed()
    if workers is not None and scheduler is not None:
        raise SettingsError("give --workers (a local cluster) or --scheduler (an existing one), not both")
    if workers is not None and workers < 1:
        raise SettingsError(f"--workers must be >= 1 (got {workers})")
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as err:
            raise WorkerError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
        with client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster, distributed.Client(cluster) as client:
        yield client


def dask_mapper(client, retries: int = RETRIES, progress: bool = True):
    """A :data:`~.stream.Mapper` running each task on the cluster; yields results as they complete."""
    distributed = _distributed()
    from tqdm.auto import tqdm

    def run(fn, args, desc):
        token = uuid.uuid4().hex[:8]
        futures = [client.submit(fn, *a, key=f"{desc.replace(' ', '-')}-{token}-{i}", retries=retries, pure=False)
                   for i, a in enumerate(args)]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in tqdm(distributed.as_completed(futures), total=len(futures), desc=f"{desc} (dask)",
                            disable=not progress):
                try:
                    result = fut.result()
                except distributed.KilledWorker as err:
                    raise WorkerError(f"a Dask worker died running {desc} task {index[fut.key] + 1} of "
                                      f"{len(futures)} (tried {retries + 1} times: {err}); nothing was written") \
                        from None
                except (OSError, TimeoutError, distributed.client.FutureCancelledError) as err:
                    raise WorkerError(f"the Dask cluster failed during {desc}: {err}; nothing was written") from None
                yield index[fut.key], result
        finally:
            client.cancel([f for f in futures if not f.done()])

    return run


def fit_streamed(source, format=None, *, resolution=None, radius=None, engine=None, key=None, priors=None,
                 config=None, progress=True, chunk_rows=None, client=None, return_stats=False,
                 block_obs: int = BLOCK_OBS, scratch=None, retries: int = RETRIES):
    """:func:`bayes_cliff.fit` for streamed sources and Dask clients (see :func:`~.stream.fit_stream`)."""
    if engine not in (None, "em"):
        raise SettingsError("streamed and Dask fits use the EM engine (engine='em'); fit SVI in memory")
    mapper = partial(serial_map, progress=progress) if client is None else dask_mapper(client, retries, progress)
    online = fit_stream(source, format, resolution=resolution, radius=radius, key=key, priors=priors, config=config,
                        chunk_rows=chunk_rows or CHUNK_ROWS, block_obs=block_obs, scratch=scratch,
                        progress=progress, mapper=mapper)
    return online if return_stats else online.map


#: input size [bytes] above which ``bayes-cliff fit`` streams without being asked
STREAM_BYTES = 1 << 30


def fit_command(args, config):
    """The streamed / Dask fit of ``bayes-cliff fit`` as an OnlineMap, or None when the command fits in memory
    (no ``--stream``/``--dask``/``--chunk-rows`` and under :data:`STREAM_BYTES` of input)."""
    import jax

    from bayes_cliff.data.readers import expand

    dask = args.dask or args.workers is not None or args.scheduler is not None
    if (args.workers is not None or args.scheduler is not None) and not args.dask:
        raise SettingsError("--workers and --scheduler go with --dask")
    if args.chunk_rows is not None and args.chunk_rows < 1:
        raise SettingsError(f"--chunk-rows must be >= 1 (got {args.chunk_rows})")
    # a missing file is left for the reader to report (one line naming it)
    big = sum(p.stat().st_size for p in expand(args.data) if p.is_file()) > STREAM_BYTES
    if not (dask or args.stream or args.chunk_rows is not None or big):
        return None
    engine = args.engine or (config.fit.engine if config else "em")
    if engine != "em":
        raise SettingsError("--stream, --chunk-rows and --dask fit with the EM engine (--engine em)")
    kw = dict(resolution=args.resolution, radius=args.radius, key=jax.random.key(args.seed), config=args.model,
              progress=not getattr(args, "quiet", False), chunk_rows=args.chunk_rows, return_stats=True)
    if not dask:
        return fit_streamed(args.data, args.format, **kw)
    with open_client(args.workers, args.scheduler) as client:
        return fit_streamed(args.data, args.format, client=client, **kw)
