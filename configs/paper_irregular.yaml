# The seed's Section 4.3: five UAVs in the x–y plane reach a pentagon in the predefined time
# t_f = 4 s (law (32), k_f = 20 as in Section 4.2) past two irregular obstacles they know only
# through the nearest point of their surface (Remark 2).
#
# The seed gives no coordinates for this scenario; these are ours: starts around a 7.5 m × 7 m
# area, an L-shaped (concave) obstacle in agent 4's straight path and an irregular pentagon in
# agent 2's, both clear of the formation's slots about the consensus point (the starts'
# centroid, since the offsets sum to zero). Prisms are tall and
# every agent flies at z = 2 m, so every avoidance normal is horizontal and the motion stays in
# the plane, as in the seed's Figs. 9–11. Other choices as in paper_predefined.yaml.
version: 1
fleet:
  name: paper-irregular
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:   # offsets: the seed's pentagon, v_i = 1.5·[cos 72i°, sin 72i°, 0]
  - {id: 1, start_enu_m: [0.0, 0.0, 2.0], offset_enu_m: [0.463525, 1.426585, 0.0]}
  - {id: 2, start_enu_m: [7.5, 0.5, 2.0], offset_enu_m: [-1.213525, 0.881678, 0.0]}
  - {id: 3, start_enu_m: [6.5, 6.0, 2.0], offset_enu_m: [-1.213525, -0.881678, 0.0]}
  - {id: 4, start_enu_m: [0.5, 6.0, 2.0], offset_enu_m: [0.463525, -1.426585, 0.0]}
  - {id: 5, start_enu_m: [3.5, -1.0, 2.0], offset_enu_m: [1.5, 0.0, 0.0]}
graph:
  edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]
control:
  law: predefined
  avoidance: seed  # the seed's own scheme: this file reproduces its figures (ours: --avoidance barrier)
  predefined: {k_f: 20.0, tf_s: 4.0}
  lambda: 5.0
  security_distance_m: 0.5
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 1000
obstacles:
  - type: prism
    name: L-block
    vertices_xy_m: [[1.0, 4.2], [2.6, 4.2], [2.6, 4.8], [1.6, 4.8], [1.6, 5.6], [1.0, 5.6]]
    z_min_m: 0.0
    z_max_m: 5.0
  - type: prism
    name: rock
    vertices_xy_m: [[5.5, 0.3], [6.3, 0.1], [6.7, 0.9], [6.2, 1.5], [5.6, 1.2]]
    z_min_m: 0.0
    z_max_m: 5.0
simulation:
  dt_s: 0.001
  duration_s: 8.0
  dynamics: ideal
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [-1, -1, 2], max_enu_m: [8, 7, 2]}
