"""``sparmodel bench``: latency, memory and scaling at paper scale against baseline graphs.

Modules: :mod:`~sparmodel.bench.scenes` (batches through the real pipeline),
:mod:`~sparmodel.bench.graphs` (sparse, distance, equal-reach, dense),
:mod:`~sparmodel.bench.timing`, :mod:`~sparmodel.bench.memory` (+ the
:mod:`~sparmodel.bench.memory_probe` subprocess), :mod:`~sparmodel.bench.flops`,
:mod:`~sparmodel.bench.report`, :mod:`~sparmodel.bench.runner` (:func:`run_bench`) and
:mod:`~sparmodel.bench.cli` (``register(app)``).
"""
