# The hand's default oracle (config.yaml picks conf/oracle/<domain>.yaml): CMA-ES over push/lift.
defaults:
  - cma
  - _self_
