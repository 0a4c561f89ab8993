# A mission (docs/missions.md): six vehicles form a ring at (0, 0, 3), fly it 23 m through two
# waypoints past two columns standing in the paths of agents 3 and 6, reshape into a line along
# x, and land. Each step in its predefined time, the formation pinned to a reference every
# agent computes from this file and the common clock (no positions sent from the ground).
# `on_agent_loss: continue`: an agent lost in flight (its process gone, a fault, silent) has
# its vehicle landed and the others fly on, their graph repaired around it; `reassign_slots`:
# at the next step boundary they re-form the ring without it, and the line is made for them.
# Gains and avoidance as paper_predefined_live.yaml (a PX4 multirotor's response, 25 Hz).
version: 1
fleet:
  name: mission-ring-line
agents:   # starts on a ring of 4 m about the first form's point; offsets: the 2 m ring
  - {id: 1, start_enu_m: [4.0, 0.0, 2.0], offset_enu_m: [-2.0, 0.0, 0.0]}
  - {id: 2, start_enu_m: [2.0, 3.464, 2.5], offset_enu_m: [-1.0, -1.732051, 0.0]}
  - {id: 3, start_enu_m: [-2.0, 3.464, 3.0], offset_enu_m: [1.0, -1.732051, 0.0]}
  - {id: 4, start_enu_m: [-4.0, 0.0, 3.5], offset_enu_m: [2.0, 0.0, 0.0]}
  - {id: 5, start_enu_m: [-2.0, -3.464, 3.0], offset_enu_m: [1.0, 1.732051, 0.0]}
  - {id: 6, start_enu_m: [2.0, -3.464, 2.5], offset_enu_m: [-1.0, 1.732051, 0.0]}
graph:
  edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 1]]
control:
  law: predefined
  avoidance: barrier
  predefined: {k_f: 1.0, tf_s: 15.0}
  lambda: 2.0
  security_distance_m: 1.0
  agent_ellipsoid: {a_m: 0.8, b_m: 0.8, c_m: 1.0, security: 1.6}
  lookahead_s: 0.3
  sensing_range_m: 3.0
  rate_hz: 25
  velocity_limits: {max_horizontal_m_s: 3.0, max_up_m_s: 2.0, max_down_m_s: 1.0}
obstacles:
  - {type: column, name: o1, center_xy_m: [4.0, 4.9], radius_m: 0.2}
  - {type: column, name: o2, center_xy_m: [16.0, 1.8], radius_m: 0.2}
mission:
  - form: {at_enu_m: [0.0, 0.0, 3.0], shape: {kind: ring, spacing_m: 2.0}, tf_s: 15}
  - move: {through_enu_m: [[10.0, 6.0, 3.0], [20.0, 0.0, 3.0]], speed_m_s: 1.2}
  - hold: {s: 3}
  - reshape: {shape: {kind: line, spacing_m: 2.0, axis_enu: [1, 0, 0]}, tf_s: 15}
  - land:
on_agent_loss: continue
reassign_slots: true  # ... and the ground re-forms the shape flown without it (docs/missions.md)
simulation:
  dt_s: 0.005
  dynamics: px4
  tolerance_m: 0.1
vehicles:
  backend: mock
  link: pymavlink
runtime:
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-8, -8, -0.5], max_enu_m: [30, 14, 8]}
