# @package _global_
# The planar quadrotor: config.yaml's defaults (30 plans, TVLQR controllers, the paper's coverage
# loop) are its measured configuration (docs/new-domain.md); only the benchmark's rows are its own.
benchmark_algos: [trajopt, toil, supervised, nearest]   # scripts/benchmark.py: DAgger's labels are an oracle call per visited state
