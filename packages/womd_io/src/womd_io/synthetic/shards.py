"""Many synthetic scenes as TFRecord shards of serialized ``Scenario`` protos."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

from .config import SynthConfig
from .scene import generate_scenario


def shard_name(shard: int, num_shards: int) -> str:
    """``synthetic.tfrecord-00003-of-00008``, the WOMD shard naming pattern."""
    return f"synthetic.tfrecord-{shard:05d}-of-{num_shards:05d}"


def shard_scene_indices(num_scenes: int, num_shards: int, shard: int) -> range:
    """Scene indices of one shard: contiguous, sizes differing by at most one."""
    base, extra = divmod(num_scenes, num_shards)
    start = shard * base + min(shard, extra)
    return range(start, start + base + (1 if shard < extra else 0))


def write_synthetic_shards(
    out_dir: str | Path,
    num_scenes: int,
    num_shards: int,
    seed: int,
    config: SynthConfig = SynthConfig(),
    on_scene: Callable[[], None] | None = None,
) -> list[Path]:
    """Write ``num_scenes`` scenes (indices ``0..num_scenes-1`` of ``seed``) into ``num_shards``
    TFRecord files under ``out_dir`` and return their paths.

    Scene ``i`` is ``generate_scenario(seed, config, index=i)`` whatever the shard count, so
    the same seed always gives the same scenes. Each shard is written atomically by
    ``womd_io.tfrecord.write_records`` (temporary name, then rename). ``on_scene()`` is called
    after every generated scene (a progress bar for a stage that takes minutes).
    """
    if num_scenes < 0:
        raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    from ..codec import scenario_to_proto
    from ..tfrecord import write_records

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for shard in range(num_shards):
        idx = shard_scene_indices(num_scenes, num_shards, shard)

        def payloads(indices: range = idx) -> Iterator[bytes]:
            for i in indices:
                yield scenario_to_proto(
                    generate_scenario(seed, config, index=i)
                ).SerializeToString()
                if on_scene is not None:
                    on_scene()

        path = out / shard_name(shard, num_shards)
        write_records(path, payloads())
        paths.append(path)
    return paths


#: seed distance of a held-out set from its training set (:func:`write_synthetic_split`)
HELDOUT_SEED_OFFSET = 1_000_003


def write_synthetic_split(
    out_dir: str | Path,
    num_train: int,
    num_heldout: int,
    seed: int,
    config: SynthConfig = SynthConfig(),
    num_shards: int = 4,
    on_scene: Callable[[], None] | None = None,
) -> tuple[list[Path], list[Path]]:
    """Shards of a training set (``seed``, up to ``num_shards`` files under ``out_dir/train``)
    and of a held-out set (``seed`` + :data:`HELDOUT_SEED_OFFSET`, one file under
    ``out_dir/heldout``): drawn from different seed streams, the two share no map or agent."""
    out = Path(out_dir)
    shards = max(1, min(num_shards, num_train))
    train = write_synthetic_shards(out / "train", num_train, shards, seed, config, on_scene)
    held = write_synthetic_shards(
        out / "heldout", num_heldout, 1, seed + HELDOUT_SEED_OFFSET, config, on_scene
    )
    return train, held
