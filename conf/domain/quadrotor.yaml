# A planar quadrotor (docs/new-domain.md): from a hover, over and under circular obstacles into
# a goal disk. State [x, z, theta, xdot, zdot, thetadot]; controls = the two rotor thrusts (N).
_target_: domains.quadrotor.domain.QuadrotorDomain
start: [0.0, 1.0]               # [x, z] hovering at rest (or the full 6-state)
goal: [8.0, 2.5]
goal_radius: 0.5
obstacles:                      # [x, z, r]: the straight line passes through both
  - [2.5, 1.0, 0.8]             # fly over it (the gap below is too low)
  - [5.0, 2.6, 0.8]             # then under it
world: [-1.0, 10.0, 5.0]        # [x_lo, x_hi, z_hi]; the ground is z = 0; leaving it fails
mass_range: [0.5, 1.5]          # kg: alpha = (mass, inertia, wind), each uniform
inertia_range: [0.01, 0.04]     # kg m^2
wind_range: [-3.0, 3.0]         # m/s horizontal air speed (drag pulls the body towards it)
arm: 0.2                        # m, rotor to centre
drag: 0.3                       # N s/m, linear drag
gravity: 9.81
u_max: 12.0                     # N per rotor, thrust in [0, u_max]: part of success
max_substep: 0.02               # RK4 substep bound of the simulator (s)
dt_clip: [0.5, 1.5]             # feedback may scale a knot's duration within this range
lqr_q: [10.0, 10.0, 1.0, 1.0, 1.0, 0.1]
lqr_r: [0.1, 0.1, 10.0]         # [u_left, u_right, dt]
lqr_qf: [100.0, 100.0, 10.0, 10.0, 10.0, 1.0]
# setting=partial: the policy observes the payload size s; the mass is hidden
payload_range: [0.0, 1.0]       # o = s ~ U(payload_range), litres
body_mass: 0.5                  # kg without payload
payload_density: 1.0            # kg/l, median
payload_log_std: 0.02           # mass | s = body_mass + s x LogNormal(payload_density, this)
partial_inertia: 0.02           # fixed (known) in the partial setting
partial_wind: 0.0
