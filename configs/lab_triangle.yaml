# The seed's Section 5: three quadrotors, one of them (agent 1, the seed's A_red) hovering still
# while the other two form a triangle about it with the finite-time law (27), one of them
# (agent 3, the seed's A_green) past an obstacle on its way.
#
# Our choices, the seed giving no coordinates: a 1.5 m equilateral triangle at 1.2 m height, a
# 0.15 m column in agent 3's path. The seed ran k = 0.02 on Parrot Bebop 2 in its own units; we
# use k = 0.3 with a 0.5 m/s speed limit (a lab-safe pace) and the first-order vehicle model
# (a velocity-tracking inner loop like the Bebop's). A static agent runs no formation law: its
# neighbours still use its position, so the consensus point is its virtual position.
version: 1
fleet:
  name: lab-triangle
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:
  - {id: 1, start_enu_m: [0.0, 0.0, 1.2], offset_enu_m: [0.0, 0.0, 0.0], static: true}
  - {id: 2, start_enu_m: [-2.5, 0.5, 1.2], offset_enu_m: [0.75, 1.299038, 0.0]}
  - {id: 3, start_enu_m: [2.8, 0.8, 1.2], offset_enu_m: [-0.75, 1.299038, 0.0]}
graph:
  edges: [[1, 2], [2, 3], [3, 1]]
control:
  law: finite
  avoidance: barrier  # every nearby obstacle and agent at once (docs/barrier.md)
  finite: {k: 0.3}
  lambda: 2.0
  security_distance_m: 0.6
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  transition_s: 0.3
  sensing_range_m: 2.5
  rate_hz: 50
  velocity_limits: {max_speed_m_s: 0.5}
obstacles:
  - {type: column, name: pole, center_xy_m: [1.6, -0.4], radius_m: 0.15}
simulation:
  dt_s: 0.005
  duration_s: 30.0
  dynamics: first-order
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [-3, -3, 1.2], max_enu_m: [3, 3, 1.2]}
runtime:
  goto_speed_m_s: 0.5  # the lab's speed limit holds on the way to the starts too
