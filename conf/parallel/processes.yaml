# Independent oracle calls (initial trajectories, batched coverage, DAgger labels) in a local
# pool of spawned worker processes, each building its oracle once.
name: processes
n_workers: null    # null: all cores
