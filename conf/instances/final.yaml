# @package _global_
# Final instances (docs/protocol.md): reported numbers only, never used to choose anything.
# The test tasks of test_seed 2000 (fresh for the rows published from conf/tuned/; test_seed 1000,
# the earlier final set, was looked at many times: results/ledger.jsonl, docs/protocol.md); how many depends on what one online solve costs
# (docs/protocol.md lists the count per domain and setting, passed as n_test=N).
test_seed: 2000
n_test: 200
