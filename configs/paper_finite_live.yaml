# The seed's Section 4.1 scenario flown live: 7 vehicles, 5 columns, the finite-time law (27)
# at 50 Hz on PX4-like vehicles. The seed's k = 0.5 brings two agents into contact on PX4's
# lagging velocity response (`gcs sim --dynamics px4`); k = 0.3 does not. Speeds limited as a
# lab would (3 m/s horizontal, 2 up, 1 down); avoidance tuned to a vehicle that lags its command
# by ~0.5 s: R = 0.9 m, R_a = 1.6, λ = 2 1/s. World, graph and ellipsoid axes as in
# paper_predefined.yaml.
version: 1
fleet:
  name: paper-finite-live
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:   # start q_i(0) from the seed; offset v_i of (21): q_vi = q_i + v_i
  - {id: 1, start_enu_m: [5, -1, 1.2], offset_enu_m: [0.463525, 1.426585, 0.0]}
  - {id: 2, start_enu_m: [3, -1, 1.2], offset_enu_m: [-1.213525, 0.881678, 0.0]}
  - {id: 3, start_enu_m: [3, 7, 4.0], offset_enu_m: [-1.213525, -0.881678, 0.0]}
  - {id: 4, start_enu_m: [5, 5, 1.5], offset_enu_m: [0.463525, -1.426585, 0.0]}
  - {id: 5, start_enu_m: [6, 1, 2.0], offset_enu_m: [1.5, 0.0, 0.0]}
  - {id: 6, start_enu_m: [7, 3, 2.5], offset_enu_m: [0.0, 0.0, -1.0]}
  - {id: 7, start_enu_m: [5, 2, 3.0], offset_enu_m: [0.0, 0.0, 1.0]}
graph:
  edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1], [6, 1], [6, 3], [7, 2], [7, 4]]
control:
  law: finite
  # the barriers (docs/barrier.md). Around the starts' consensus point agent 2's slot lies
  # 0.40 m from column o2's surface, so R is 0.38 m: the barrier holds R strictly, and at the
  # seed scheme's 0.9 m it would hold the formation short (clear_slots needs the predefined
  # law's time base). The seed's scheme here came 0.55 m close (centres, contact < 0.5 m) in
  # `gcs sim` and into a contact live in CI (agents 2 and 5 0.44 m apart at 4.7 s)
  avoidance: barrier
  predefined: {k_f: 1.0, tf_s: 20.0}
  finite: {k: 0.3}
  lambda: 2.0
  security_distance_m: 0.38
  lookahead_s: 0.3  # the barriers' lag margin, as in paper_predefined_live.yaml
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.6}
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 50  # not 25: the live flight came 0.49 m close at 25 Hz (docs/performance.md)
  velocity_limits: {max_horizontal_m_s: 3.0, max_up_m_s: 2.0, max_down_m_s: 1.0}
obstacles:
  - {type: column, name: o1, center_xy_m: [4, 6], radius_m: 0.2}
  - {type: column, name: o2, center_xy_m: [6, 2], radius_m: 0.2}
  - {type: column, name: o3, center_xy_m: [2, 0], radius_m: 0.2}
  - {type: column, name: o4, center_xy_m: [2, 3], radius_m: 0.2}
  - {type: column, name: o5, center_xy_m: [6, 7], radius_m: 0.2}
simulation:
  dt_s: 0.005
  duration_s: 26.0
  dynamics: px4
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [1, -2, 1], max_enu_m: [8, 8, 4]}
vehicles:
  backend: mock
  link: pymavlink
runtime:
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-5, -6, -0.5], max_enu_m: [12, 12, 8]}
