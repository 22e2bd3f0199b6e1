# @package _global_
# Final instances (docs/protocol.md): reported numbers only, never used to choose anything.
# The test tasks of test_seed 1000; how many depends on what one online solve costs
# (docs/protocol.md lists the count per domain and setting, passed as n_test=N).
test_seed: 1000
n_test: 200
