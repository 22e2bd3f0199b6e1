# @package _global_
# Development instances: the test tasks drawn with test_seed (conf/config.yaml: 1) and the
# validation tasks (seed stream [seed, 1]). Every choice (defaults, bandwidths, variants) is made
# here. This option sets nothing: the config's and the experiment's own test_seed / n_test stand.
