# A denser world than the seed's (issue 13): 20 agents, 15 columns, a random connected graph
# of 40 edges per random start. Two rings of 10 (radius 2 m, at 1 m below and above the
# consensus point, turned 18 degrees) form at the centroid of the starts, in a clearing ringed
# by a forest of 15 columns (7 on a ring of 4.4 m, 8 on one of 6.2 m; 1.4-2.4 m between
# neighbouring columns' surfaces, each with a security distance of 0.5 m); the starts are drawn
# over the whole 14 m square, so most agents cross the forest. The centroid of 20 uniform
# starts varies by about 0.9 m per axis, so in about 1 start in 8 some slot ends inside a
# column's security distance: there the formation comes in only if its consensus moves (the
# `blocked_slots` of a Monte-Carlo run). Otherwise as in the seed's world: ideal dynamics, the
# predefined-time law (32) at 500 Hz (k_f = 10: k_f·λ_max·T stays below 0.25 for the graphs
# drawn, λ_max ≤ 10.7 over 50 of them), agent ellipsoids as in the seed.
#   gcs sim configs/dense_world.yaml --monte-carlo 200 --avoidance both --out DIR
version: 1
fleet:
  name: dense-world
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:   # the starts below are one draw; --random-start / --monte-carlo draw their own
  - {id: 1, start_enu_m: [-5.20, -0.01, 3.30], offset_enu_m: [-2.0000, -0.0000, 1.0]}
  - {id: 2, start_enu_m: [-6.60, -4.93, 4.28], offset_enu_m: [-1.6180, -1.1756, 1.0]}
  - {id: 3, start_enu_m: [1.71, -1.83, 3.03], offset_enu_m: [-0.6180, -1.9021, 1.0]}
  - {id: 4, start_enu_m: [2.28, -3.15, 1.91], offset_enu_m: [0.6180, -1.9021, 1.0]}
  - {id: 5, start_enu_m: [4.03, 2.39, 3.04], offset_enu_m: [1.6180, -1.1756, 1.0]}
  - {id: 6, start_enu_m: [-2.05, 1.28, 2.21], offset_enu_m: [2.0000, -0.0000, 1.0]}
  - {id: 7, start_enu_m: [4.23, 5.14, 1.89], offset_enu_m: [1.6180, 1.1756, 1.0]}
  - {id: 8, start_enu_m: [-0.46, -3.12, 1.75], offset_enu_m: [0.6180, 1.9021, 1.0]}
  - {id: 9, start_enu_m: [2.43, -4.17, 4.20], offset_enu_m: [-0.6180, 1.9021, 1.0]}
  - {id: 10, start_enu_m: [-3.96, -6.54, 2.10], offset_enu_m: [-1.6180, 1.1756, 1.0]}
  - {id: 11, start_enu_m: [-2.16, -0.44, 4.22], offset_enu_m: [-1.9021, -0.6180, -1.0]}
  - {id: 12, start_enu_m: [-4.76, 6.95, 2.88], offset_enu_m: [-1.1756, -1.6180, -1.0]}
  - {id: 13, start_enu_m: [-6.66, 4.75, 2.90], offset_enu_m: [-0.0000, -2.0000, -1.0]}
  - {id: 14, start_enu_m: [-5.22, 3.35, 2.09], offset_enu_m: [1.1756, -1.6180, -1.0]}
  - {id: 15, start_enu_m: [-5.70, -6.75, 2.38], offset_enu_m: [1.9021, -0.6180, -1.0]}
  - {id: 16, start_enu_m: [3.18, -0.10, 4.06], offset_enu_m: [1.9021, 0.6180, -1.0]}
  - {id: 17, start_enu_m: [6.70, 6.17, 2.52], offset_enu_m: [1.1756, 1.6180, -1.0]}
  - {id: 18, start_enu_m: [-0.90, -2.60, 3.74], offset_enu_m: [0.0000, 2.0000, -1.0]}
  - {id: 19, start_enu_m: [0.64, 2.26, 3.58], offset_enu_m: [-1.1756, 1.6180, -1.0]}
  - {id: 20, start_enu_m: [1.77, -4.99, 2.83], offset_enu_m: [-1.9021, 0.6180, -1.0]}
graph:   # two rings joined by five rungs; random starts draw their own (random_graph_edges)
  edges: [[1,2], [2,3], [3,4], [4,5], [5,6], [6,7], [7,8], [8,9], [9,10], [10,1], [11,12], [12,13], [13,14], [14,15], [15,16], [16,17], [17,18], [18,19], [19,20], [20,11], [1,11], [3,13], [5,15], [7,17], [9,19]]
control:
  law: predefined
  avoidance: barrier  # the study's flags choose: --avoidance both runs the seed's beside it
  clear_slots: true  # 200 of 200 random starts form (docs/barrier.md); the barrier alone 193
  predefined: {k_f: 10.0, tf_s: 6.0}
  lambda: 5.0
  security_distance_m: 0.5
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 500
obstacles:
  - {type: column, name: c1, center_xy_m: [4.31, 0.87], radius_m: 0.2}
  - {type: column, name: c2, center_xy_m: [2.01, 3.92], radius_m: 0.2}
  - {type: column, name: c3, center_xy_m: [-1.81, 4.01], radius_m: 0.2}
  - {type: column, name: c4, center_xy_m: [-4.26, 1.08], radius_m: 0.2}
  - {type: column, name: c5, center_xy_m: [-3.51, -2.66], radius_m: 0.2}
  - {type: column, name: c6, center_xy_m: [-0.11, -4.40], radius_m: 0.2}
  - {type: column, name: c7, center_xy_m: [3.37, -2.83], radius_m: 0.2}
  - {type: column, name: c8, center_xy_m: [5.44, 2.97], radius_m: 0.2}
  - {type: column, name: c9, center_xy_m: [1.75, 5.95], radius_m: 0.2}
  - {type: column, name: c10, center_xy_m: [-2.97, 5.44], radius_m: 0.2}
  - {type: column, name: c11, center_xy_m: [-5.95, 1.75], radius_m: 0.2}
  - {type: column, name: c12, center_xy_m: [-5.44, -2.97], radius_m: 0.2}
  - {type: column, name: c13, center_xy_m: [-1.75, -5.95], radius_m: 0.2}
  - {type: column, name: c14, center_xy_m: [2.97, -5.44], radius_m: 0.2}
  - {type: column, name: c15, center_xy_m: [5.95, -1.75], radius_m: 0.2}
simulation:
  dt_s: 0.002
  duration_s: 10.0
  dynamics: ideal
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [-7, -7, 1.5], max_enu_m: [7, 7, 4.5]}
  random_graph_edges: 40
