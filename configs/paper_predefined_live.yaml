# The seed's Section 4.2 scenario flown live: 7 vehicles, 5 columns, the predefined-time law
# (32) with gains a PX4 multirotor can follow. On PX4's measured velocity response the seed's
# k_f = 20 at 50 Hz never converges (docs/px4-response.md; `bench/px4_gain_scan.py`): here k_f = 1
# (k_f·λ_max = 5.2 1/s) and t_f = 20 s, what the seed's own flight experiments used. Speeds
# limited as a lab would (3 m/s horizontal, 2 up, 1 down); avoidance tuned to a vehicle that
# lags its command by ~0.5 s (swept in `gcs sim --dynamics px4`): R_a = 1.6, λ = 2 1/s.
# World and graph as in paper_predefined.yaml. For PX4's estimate errors (0.1-0.2 m per
# vehicle, so up to ~0.6 m between two) the margins are wider than the seed's: agents'
# ellipsoid a = b = 0.8 m (avoidance from 1.5 m side by side), R = 1.0 m from the columns, and
# `lookahead_s: 0.3` (beyond the seed: the barriers' lag margin; under the seed's scheme,
# obstacles judged 0.3 s ahead). Avoidance: the barriers, with `clear_slots` moving the
# formation's point off the four slots its own start puts inside R (docs/barrier.md). Swept,
# under the seed's scheme, with
# `gcs sim configs/px4_sitl.yaml --monte-carlo 24 --noise --keep-start` (24 noise seeds):
# 1 run with a true contact instead of 6 (a = 0.5 m, R = 0.9 m, no look-ahead), smallest
# column clearance 0.52 m instead of 0.15 m. R = 1.1 m would not fit the formation: agents 1,
# 3, 4 and 5 end pressed against it and the error stays 0.053 m, over the 0.05 m tolerance.
version: 1
fleet:
  name: paper-predefined-live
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
  law: predefined
  avoidance: barrier  # every nearby obstacle and agent at once (docs/barrier.md)
  clear_slots: true  # the consensus point moved off the columns that block a slot
  predefined: {k_f: 1.0, tf_s: 20.0}
  finite: {k: 0.5}
  lambda: 2.0
  security_distance_m: 1.0
  agent_ellipsoid: {a_m: 0.8, b_m: 0.8, c_m: 1.0, security: 1.6}
  lookahead_s: 0.3
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 25  # setpoints as MAVSDK streams them (20 Hz; PX4 wants > 2): see docs/performance.md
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
