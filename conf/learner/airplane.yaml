# The airplane's learner (config.yaml picks conf/learner/<domain>.yaml): TVLQR local controllers,
# best measured on development instances (test_seed=1; docs/history/readme.md). learner=rf swaps it.
defaults:
  - tvlqr
  - _self_
