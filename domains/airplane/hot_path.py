"""What the compiled hot path (toil/compiled.py) needs to know about the airplane's per-step methods.

`AirplaneDomain.features` is `[state, condition]`, `state_difference` wraps the heading
(column 2) to [-pi, pi), and `clip_control` clips u to +-u_max and the duration to `dt_clip`
times the knot's own. The generator checks each of these against the domain's methods on
probe inputs before it trusts them, so a change there falls back to the reference path.
"""

from toil.types import HotPathSpec


def hot_path_spec(domain) -> HotPathSpec:
    u_max = float(domain.u_max)
    return HotPathSpec(wrap_columns=(2,), control_low=(-u_max,) * domain.control_dim,
                       control_high=(u_max,) * domain.control_dim,
                       duration_clip=(float(domain.dt_clip[0]), float(domain.dt_clip[1])))
