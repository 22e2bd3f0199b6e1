# Look-up table: execute the initial plan with the nearest condition, open loop.
name: nearest
_target_: toil.algorithms.nearest.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
answers_from: null   # a TOIL run directory: the table holds every plan TOIL's oracle solved from the start (scripts/benchmark.py gives its TOIL row's); null: one initial call per training task
