"""Engines that run the per-image and per-pair work of :mod:`cvmrdesc.sfm`.

- ``local``: in this process, one image (or chunk of pairs) after another; the extractor already
  describes chunks of each image's keypoints on every core.
- ``ray``: on Ray (extra ``cvmrdesc[ray]``). Extraction is a Ray Data pipeline over the image names,
  mapped by an actor pool in which each actor holds one extractor (one model load per worker, one
  CPU each); matching is one Ray task per chunk of pairs. ``ray_address`` joins an existing
  cluster (``ray start --head`` on one machine, ``ray start --address=HEAD:6379`` on the others;
  every node must see the images and the features file at the same absolute paths, e.g. on NFS,
  and have the same cvmrdesc installed: a worker with another model version stops the run).
  ``auto`` joins the cluster already running on this machine (``ray start``). Without an address a
  new local instance is started on this machine's cores, whatever ``RAY_ADDRESS`` says. Results
  reach the driver, which alone writes the files; a kill loses what the workers held in flight.

Both engines run the same :class:`cvmrdesc.sfm.ImageDescriber` and :class:`cvmrdesc.sfm.PairMatcher`,
and the files do not depend on the order results arrive in, so their outputs are identical.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from cvmrdesc.features_io import Features
from cvmrdesc.files import ImageReadError

ENGINES = ("local", "ray")
PAIRS_PER_CHUNK = 256


def _progress(items, total: int, label: str, enabled: bool):
    """A tqdm bar over ``items`` (or to update by hand when None); a silent one when not ``enabled``."""
    from tqdm import tqdm

    return tqdm(items, total=total, desc=label, unit=label.split()[-1], disable=not enabled)


CHUNKS_PER_WORKER = 4  # so a small collection still keeps every worker busy, and a slow chunk hides


def _chunks(pairs: Sequence, size: int = PAIRS_PER_CHUNK) -> list[Sequence]:
    return [pairs[k : k + size] for k in range(0, len(pairs), size)]


def chunk_size(pairs: int, workers: int) -> int:
    """Pairs per Ray task: about :data:`CHUNKS_PER_WORKER` tasks per worker, 1 to :data:`PAIRS_PER_CHUNK`."""
    return max(1, min(PAIRS_PER_CHUNK, -(-pairs // (CHUNKS_PER_WORKER * workers))))


class LocalEngine:
    """The work in this process."""

    def describe(self, describer, image_dir: Path, names: Sequence[str], progress: bool) -> Iterator[tuple]:
        for name in _progress(names, len(names), "describing images", progress):
            try:
                yield name, describer(image_dir / name)
            except ImageReadError as error:
                yield name, error

    def match(self, matcher, pairs: Sequence[tuple[str, str]], progress: bool) -> Iterator[tuple]:
        bar = _progress(None, len(pairs), "matching pairs", progress)
        for chunk in _chunks(pairs):
            yield from matcher(chunk)
            bar.update(len(chunk))
        bar.close()


def _pack(features: Features) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **features.to_arrays())
    return buffer.getvalue()


def _unpack(payload: bytes) -> Features:
    with np.load(io.BytesIO(payload), allow_pickle=False) as data:
        return Features.from_arrays({name: data[name] for name in data.files})


class _DescribeActor:
    """A Ray Data actor: one extractor (one onnxruntime thread) per worker, reused for every image."""

    def __init__(self, describer, image_dir: str):
        describer.num_threads = 1
        self.describer, self.image_dir = describer, Path(image_dir)

    def __call__(self, batch: dict) -> dict:
        payloads, errors = [], []
        for name in batch["name"]:
            try:
                payloads.append(_pack(self.describer(self.image_dir / name)))
                errors.append("")
            except ImageReadError as error:
                payloads.append(b"")
                errors.append(error.reason)
        return {"name": list(batch["name"]), "payload": payloads, "error": errors}


class RayEngine:
    """The work on a Ray cluster (a local instance when no address is given)."""

    def __init__(self, address: str | None = None, workers: int | None = None):
        import ray

        if not ray.is_initialized():
            ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, configure_logging=False)
        self.ray = ray
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))

    def describe(self, describer, image_dir: Path, names: Sequence[str], progress: bool) -> Iterator[tuple]:
        if not names:
            return
        dataset = self.ray.data.from_items([{"name": name} for name in names]).map_batches(
            _DescribeActor,
            fn_constructor_kwargs={"describer": describer, "image_dir": str(image_dir)},
            batch_size=1,
            compute=self.ray.data.ActorPoolStrategy(size=min(self.workers, len(names))),
            num_cpus=1,
        )
        rows = _progress(dataset.iter_rows(), len(names), "describing images", progress)
        try:
            for row in rows:
                name = row["name"]
                yield name, ImageReadError(image_dir / name, row["error"]) if row["error"] else _unpack(row["payload"])
        except self.ray.exceptions.RayError as error:
            raise RuntimeError(f"a Ray worker failed while describing images: {error}") from error

    def match(self, matcher, pairs: Sequence[tuple[str, str]], progress: bool) -> Iterator[tuple]:
        task = self.ray.remote(num_cpus=1)(lambda m, chunk: m(chunk))
        pending = [task.remote(matcher, chunk) for chunk in _chunks(pairs, chunk_size(len(pairs), self.workers))]
        bar = _progress(None, len(pairs), "matching pairs", progress)
        try:
            while pending:
                done, pending = self.ray.wait(pending, num_returns=1)
                results = self.ray.get(done[0])
                yield from results
                bar.update(len(results))
        except self.ray.exceptions.RayError as error:
            raise RuntimeError(f"a Ray task failed while matching pairs: {error}") from error
        finally:
            for ref in pending:  # after a failure or an interruption, stop what has not run
                self.ray.cancel(ref)
            bar.close()


def make_engine(engine: str, ray_address: str | None = None, workers: int | None = None):
    """The engine named ``engine`` (``local`` or ``ray``)."""
    if engine == "local":
        if ray_address is not None:
            raise ValueError("--ray-address needs --engine ray")
        return LocalEngine()
    if engine == "ray":
        return RayEngine(ray_address, workers)
    raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
