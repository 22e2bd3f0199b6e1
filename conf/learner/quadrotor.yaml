# The planar quadrotor's learner (config.yaml picks conf/learner/<domain>.yaml): TVLQR local
# controllers, as on the airplane (docs/new-domain.md). learner=rf swaps it.
defaults:
  - tvlqr
  - _self_
