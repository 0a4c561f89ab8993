# The seed's Section 4.2 scenario flown live with the tracking law (beyond the seed,
# agents/control/tracking.py, docs/tracking.md): the formation at t_f = 4 s on PX4's velocity
# response, which neither of the seed's laws reaches (paper_predefined_live.yaml needs
# t_f = 20 s). The fleet agrees on the consensus point first (a computation over the bus), moves
# it off the columns where a slot would lie inside R, plans detours that keep the references
# apart, and each agent flies the inverse of PX4's fitted response along its own reference,
# with local position feedback k_p = 1 1/s.
# World, starts, offsets and graph as in paper_predefined.yaml, and the seed's safety sizes
# (ellipsoid a = b = 0.5 m, c = 1 m, R_a = 1; R = 0.5 m): noise off, the planned references keep
# agents 0.2 m beyond them, and the seed's avoidance runs on top. Speeds: t_f = 4 s asks agent
# 3 for about 4.5 m/s; `gcs check` gives the shortest t_f the limits allow (3.69 s here) and
# refuses a shorter one. 6 m/s horizontal, PX4's own 3 m/s up and 1.5 m/s down.
version: 1
fleet:
  name: paper-tracking-live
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
  law: tracking
  # the seed's scheme: on the planned references it never acts; the barriers' filter does,
  # and the formation comes at 4.76 s, not 3.52 s (`gcs sim ... --avoidance barrier`)
  avoidance: seed
  tracking: {tf_s: 4.0, k_p: 1.0}
  lambda: 5.0
  security_distance_m: 0.5
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 25  # setpoints as MAVSDK streams them (20 Hz; PX4 wants > 2): see docs/performance.md
  velocity_limits: {max_horizontal_m_s: 6.0, max_up_m_s: 3.0, max_down_m_s: 1.5}
obstacles:
  - {type: column, name: o1, center_xy_m: [4, 6], radius_m: 0.2}
  - {type: column, name: o2, center_xy_m: [6, 2], radius_m: 0.2}
  - {type: column, name: o3, center_xy_m: [2, 0], radius_m: 0.2}
  - {type: column, name: o4, center_xy_m: [2, 3], radius_m: 0.2}
  - {type: column, name: o5, center_xy_m: [6, 7], radius_m: 0.2}
simulation:
  dt_s: 0.005
  duration_s: 10.0
  dynamics: px4
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [1, -2, 1], max_enu_m: [8, 8, 4]}
vehicles:
  backend: mock
  link: pymavlink
  # PX4's fitted offboard response (docs/px4-response.md), which the mock flies. On another
  # airframe set identify: true, and each agent measures its own vehicle's at its start (a
  # 0.25 m/s doublet, then a fit: about 10 s): a heavier frame flown on PX4's numbers ends this
  # scenario in contact. On this one the fit only adds its own error (20 of 23 live random
  # starts meet issue 14's bar with it, 23 of 23 without: docs/tracking.md)
  response: {model: px4, identify: false}
runtime:
  # 0: the law as designed. The references reach 3.0 m/s (commands 4.4): a stalled agent host's
  # vehicles fly about 4.5 m unsteered (PX4's 1 s of offboard loss, then braking); frozen 1.5 s
  # mid-formation, agent 3 went into column o2. 1.7 keeps every command safe to be frozen with (agents/control/freeze.py) and
  # flew that stall without contact, but the formation is then not in by t_f, nor within
  # gcs launch's 18 s (docs/tracking.md). gcs check and gcs launch warn of it
  freeze_safe_s: 0.0
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-5, -6, -0.5], max_enu_m: [12, 12, 8]}
