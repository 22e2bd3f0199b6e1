# Look-up table: execute the initial plan with the nearest condition, open loop.
name: nearest
_target_: toil.algorithms.nearest.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
