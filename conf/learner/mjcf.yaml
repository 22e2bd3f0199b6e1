# A MuJoCo model's learner (config.yaml picks conf/learner/<domain>.yaml): TVLQR local
# controllers, the default every domain=mjcf measurement used (docs/mjcf.md). learner=rf swaps it.
defaults:
  - tvlqr
  - _self_
