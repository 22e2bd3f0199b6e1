# TOIL's own keys of the partially observable airplane's default (conf/tuned/airplane_partial.yaml):
# no coverage calls, the robust plans' members already cover the posterior.
max_passes: 0
