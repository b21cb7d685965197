"""Training data: a torch ``Dataset`` over the scenegraph cache, block-diagonal collation and a
seeded, node-bounded, rank-aware batch sampler.

* :class:`SceneDataset` reads one :class:`scenegraph.graph.SceneGraph` per index from a
  ``scenegraph.cache.GraphCache`` (memory-mapped; the cache is opened lazily in each DataLoader
  worker, so no copy of the cache is pickled into workers) or from an in-memory sequence.
* :func:`collate_scenes` merges a list of graphs with ``scenegraph.collate.collate`` into one
  block-diagonal graph and converts it to a :class:`sparmodel.batch.GraphBatch`.
* :class:`SceneBatchSampler` shuffles with ``numpy.random.default_rng([seed, epoch])``, groups
  consecutive scenes into batches of at most ``batch_scenes`` scenes and (optionally)
  ``max_nodes`` agent + lane nodes, then deals batches round-robin to ``num_replicas`` ranks (like
  ``DistributedSampler``: every rank gets the same number of batches, the tail is padded by
  wrapping around, or dropped with ``drop_last``). ``set_epoch`` and ``state_dict`` /
  ``load_state_dict`` (epoch, next batch) make resuming exact.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scenegraph.graph import SceneGraph
from torch.utils.data import DataLoader, Dataset, Sampler

from sparmodel.batch import GraphBatch

if TYPE_CHECKING:
    from scenegraph.config import GraphConfig


class SceneDataset(Dataset[SceneGraph]):
    """Scenes of a graph cache directory (or of a given sequence of graphs).

    ``verify``: check every shard's CRC-32C when the cache is opened (a full read; by default
    only the cheap structural checks run); ``allow_partial``: serve the intact shards and warn
    about the rest instead of failing (``scenegraph.cache.open_cache``).
    """

    def __init__(
        self,
        source: str | Path | Sequence[SceneGraph],
        *,
        verify: bool = False,
        allow_partial: bool = False,
    ) -> None:
        self._graphs: Sequence[SceneGraph] | None = None
        self._cache: Any = None
        self.path: Path | None = None
        self.verify, self.allow_partial = verify, allow_partial
        self._verified = False  # the CRC pass runs once, not again in every DataLoader worker
        if isinstance(source, (str, Path)):
            self.path = Path(source)
            if not self.path.exists():
                raise FileNotFoundError(f"graph cache {self.path} does not exist")
            self._length = len(self._open())
        else:
            self._graphs = source
            self._length = len(source)
        self._sizes: np.ndarray | None = None

    def _open(self) -> Any:
        if self._cache is None:
            from scenegraph.cache import open_cache

            if self.path is None:
                raise RuntimeError("SceneDataset over in-memory graphs has no cache to open")
            self._cache = open_cache(
                self.path,
                verify=self.verify and not self._verified,
                allow_partial=self.allow_partial,
            )
            self._verified = True
        return self._cache

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = None  # reopened (memory-mapped) in each worker
        return state

    def __len__(self) -> int:
        return self._length

    @property
    def graph_config(self) -> dict[str, Any] | None:
        """The ``scenegraph.config.GraphConfig`` of the cache as a dict (``None`` in memory)."""
        if self._graphs is not None:
            return None
        cfg = getattr(self._open(), "config", None)
        return cfg.to_dict() if cfg is not None else None

    def __getitem__(self, index: int) -> SceneGraph:
        if not 0 <= index < self._length:
            raise IndexError(f"scene index {index} out of range [0, {self._length})")
        if self._graphs is not None:
            return self._graphs[index]
        return self._open()[index]

    def node_counts(self) -> np.ndarray:
        """``[N]`` int64 agents + lanes per scene (from the cache's index when it has one,
        else read once from the memory-mapped graphs)."""
        if self._sizes is None:
            cache = self._open() if self._graphs is None else None
            sizes = None
            for attr in ("node_counts", "num_nodes"):
                fn = getattr(cache, attr, None)
                if callable(fn):
                    sizes = np.asarray(fn(), dtype=np.int64)
                    break
            if sizes is None:
                sizes = np.array(
                    [self[i].agents.num_nodes + self[i].lanes.num_nodes for i in range(len(self))],
                    dtype=np.int64,
                )
            self._sizes = sizes
        return self._sizes


def collate_graphs(graphs: Sequence[SceneGraph]) -> SceneGraph:
    """Block-diagonal union of ``graphs`` (``scenegraph.collate.collate``)."""
    if not graphs:
        raise ValueError("collate_graphs: empty batch")
    from scenegraph.collate import collate

    return collate(list(graphs))


def collate_scenes(graphs: Sequence[SceneGraph]) -> GraphBatch:
    """DataLoader ``collate_fn``: graphs -> one block-diagonal :class:`GraphBatch` (CPU)."""
    return GraphBatch.from_graph(collate_graphs(graphs))


class SceneBatchSampler(Sampler[list[int]]):
    """Batches of scene indices; see the module docstring.

    ``sizes`` ``[N]`` nodes per scene (needed only with ``max_nodes``), or an ``int`` count.
    ``even=False`` skips the padding/dropping that gives every rank the same number of batches
    (evaluation: every scene exactly once over all ranks).
    """

    def __init__(
        self,
        sizes: int | Sequence[int] | np.ndarray,
        batch_scenes: int,
        max_nodes: int | None = None,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
        even: bool = True,
    ) -> None:
        if isinstance(sizes, (int, np.integer)):
            self.sizes = np.ones(int(sizes), dtype=np.int64)
        else:
            self.sizes = np.asarray(sizes, dtype=np.int64)
        if batch_scenes <= 0:
            raise ValueError(f"batch_scenes must be positive, got {batch_scenes}")
        if max_nodes is not None and max_nodes <= 0:
            raise ValueError(f"max_nodes must be positive, got {max_nodes}")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} not in [0, {num_replicas})")
        self.batch_scenes, self.max_nodes = batch_scenes, max_nodes
        self.shuffle, self.seed, self.drop_last = shuffle, seed, drop_last
        self.num_replicas, self.rank, self.even = num_replicas, rank, even
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch (its shuffle) and the first batch to yield (for mid-epoch resume)."""
        self.epoch, self.start_batch = int(epoch), int(start_batch)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "start_batch": self.start_batch, "seed": self.seed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state["seed"]) != self.seed:
            raise ValueError(f"sampler seed {self.seed} differs from checkpoint {state['seed']}")
        self.set_epoch(int(state["epoch"]), int(state["start_batch"]))

    def global_batches(self) -> list[list[int]]:
        """All batches of this epoch, before dealing to ranks."""
        n = self.sizes.shape[0]
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(n)
        else:
            order = np.arange(n)
        batches: list[list[int]] = []
        cur: list[int] = []
        nodes = 0
        for i in order.tolist():
            s = int(self.sizes[i])
            full = len(cur) >= self.batch_scenes or (
                self.max_nodes is not None and cur and nodes + s > self.max_nodes
            )
            if full:
                batches.append(cur)
                cur, nodes = [], 0
            cur.append(i)
            nodes += s
        if cur and not (self.drop_last and len(cur) < self.batch_scenes and self.max_nodes is None):
            batches.append(cur)
        return batches

    def rank_batches(self) -> list[list[int]]:
        """This rank's batches of this epoch (all ranks get the same count)."""
        batches = self.global_batches()
        w = self.num_replicas
        if w > 1 and batches and self.even:
            if self.drop_last:
                batches = batches[: len(batches) // w * w]
            else:
                pad = (-len(batches)) % w
                batches = batches + [batches[i % len(batches)] for i in range(pad)]
        return batches[self.rank :: w]

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.rank_batches()[self.start_batch :]

    def __len__(self) -> int:
        return max(len(self.rank_batches()) - self.start_batch, 0)


def make_loader(
    dataset: SceneDataset,
    sampler: SceneBatchSampler,
    workers: int = 0,
    pin_memory: bool = False,
) -> DataLoader[Any]:
    """A DataLoader that yields collated :class:`GraphBatch` objects."""
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate_scenes,
        num_workers=workers,
        pin_memory=pin_memory,
        persistent_workers=False,
        prefetch_factor=4 if workers > 0 else None,
    )


def load_graphs(
    parquet: str | Path, cache_root: str | Path, config: GraphConfig, workers: int = 1
) -> list[SceneGraph]:
    """Build (or reuse) the graph cache of the Parquet dataset ``parquet`` for ``config`` under
    ``cache_root`` and read every scene into memory (for :class:`SceneDataset` over in-memory
    graphs and for prediction)."""
    from scenegraph.cache import build_cache, open_cache

    return list(open_cache(build_cache(parquet, cache_root, config, workers=workers), config))


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch RNGs."""
    import random

    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - seeds third-party users of the global RNG
    torch.manual_seed(seed)
