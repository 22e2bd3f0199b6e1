# Online trajectory optimization: call the oracle from x0 for every test task.
name: trajopt
_target_: toil.algorithms.trajopt.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
