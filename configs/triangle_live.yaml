# Three vehicles form a 1.5 m triangle live: the smallest fleet the agents' integration test
# flies (mock or PX4 SITL). Gains a PX4-like vehicle can follow (docs/px4-response.md): the
# predefined-time law with k_f = 0.8 (k_f·λ_max = 2.4 1/s) and t_f = 8 s, at 25 Hz.
version: 1
fleet:
  name: triangle
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:
  - {id: 1, start_enu_m: [0.0, 0.0, 2.0], offset_enu_m: [0.0, -0.866, 0.0]}
  - {id: 2, start_enu_m: [4.0, 0.0, 2.5], offset_enu_m: [0.75, 0.433, 0.0]}
  - {id: 3, start_enu_m: [1.0, 4.0, 3.0], offset_enu_m: [-0.75, 0.433, 0.0]}
graph:
  edges: [[1, 2], [2, 3], [3, 1]]
control:
  law: predefined
  avoidance: barrier  # every nearby obstacle and agent at once (docs/barrier.md)
  predefined: {k_f: 0.8, tf_s: 8.0}
  finite: {k: 0.3}
  rate_hz: 25  # setpoints as MAVSDK streams them (20 Hz; PX4 wants > 2): see docs/performance.md
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  velocity_limits: {max_horizontal_m_s: 2.0, max_up_m_s: 1.5, max_down_m_s: 1.0}
simulation:
  dt_s: 0.005
  duration_s: 14.0
  dynamics: px4
vehicles:
  backend: mock
  link: pymavlink
runtime:
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-10, -10, -0.5], max_enu_m: [15, 15, 10]}
