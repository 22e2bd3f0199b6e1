# Each local controller: its trajectory's nominal control at the nearest knot plus a
# time-varying LQR correction (speed deviation included). No regressor.
_target_: toil.generator.ControllerSpec
name: tvlqr
regressor: null
feedback: true
