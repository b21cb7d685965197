"""``sparmodel bench``: latency, memory and scaling at paper scale against baseline graphs.

Modules: :mod:`~sparmodel.bench.scenes` (batches through the real pipeline),
:mod:`~sparmodel.bench.graphs` (sparse, distance, equal-reach, dense),
:mod:`~sparmodel.bench.timing`, :mod:`~sparmodel.bench.memory` (+ the
:mod:`~sparmodel.bench.memory_probe` subprocess), :mod:`~sparmodel.bench.flops`,
:mod:`~sparmodel.bench.report`, :mod:`~sparmodel.bench.runner` (:func:`run_bench`) and
:mod:`~sparmodel.bench.cli` (``register(app)``).

Public API (``from sparmodel.bench import ...``; names are imported on first use)::

    BenchOptions, run_bench, SceneSource, ScenePool, open_pool, select_scenes, order_typical,
    make_batches, ModelSpec, build_model, module_times, op_table
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from womd_io.lazy import export_lazily

if TYPE_CHECKING:
    from sparmodel.bench.models import ModelSpec, build_model
    from sparmodel.bench.profile import module_times, op_table
    from sparmodel.bench.runner import BenchOptions, run_bench
    from sparmodel.bench.scenes import (
        ScenePool,
        SceneSource,
        make_batches,
        open_pool,
        order_typical,
        select_scenes,
    )

#: public name -> defining module
_EXPORTS = {
    **dict.fromkeys(("ModelSpec", "build_model"), "sparmodel.bench.models"),
    **dict.fromkeys(("module_times", "op_table"), "sparmodel.bench.profile"),
    **dict.fromkeys(("BenchOptions", "run_bench"), "sparmodel.bench.runner"),
    **dict.fromkeys(
        ("ScenePool", "SceneSource", "make_batches", "open_pool", "order_typical",
         "select_scenes"),
        "sparmodel.bench.scenes",
    ),
}  # fmt: skip

export_lazily(__name__, _EXPORTS)

__all__ = [
    "BenchOptions",
    "ModelSpec",
    "ScenePool",
    "SceneSource",
    "build_model",
    "make_batches",
    "module_times",
    "op_table",
    "open_pool",
    "order_typical",
    "run_bench",
    "select_scenes",
]
