# The seed's Section 4.1: the same seven UAVs and world, with the finite-time law (27), k = 0.5;
# the seed reports consensus "in around 5 seconds".
#
# Choices the seed leaves open, made once here (the same as in paper_predefined.yaml):
# - graph (Fig. 1a is not given in the text): the ring 1-2-3-4-5-1 with agent 6 tied to 1 and 3
#   and agent 7 to 2 and 4; λ2(L) = 1.32, λmax(L) = 5.21, unit weights (a_ij = 1, as the seed).
# - columns: radius 0.2 m (the seed gives only their centres), from the ground up.
# - agent safety ellipsoid (16): a = b = 0.5 m (twice the 0.25 m body radius: its surface is
#   body contact side by side), c = 1.0 m (downwash), R_a = 1.0 on ρ of (16): avoidance starts
#   0.71 m apart side by side and 1.41 m apart one above the other.
# - λ = 5 1/s for ė_o = −λ e_o; sensing range 3 m.
# - rate 1 kHz and dt 1 ms: the seed's figures are of an ideal integrator stepped finely.
version: 1
fleet:
  name: paper-finite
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
  avoidance: seed  # the seed's own scheme: this file reproduces its figures (ours: --avoidance barrier)
  predefined: {k_f: 20.0, tf_s: 4.0}
  finite: {k: 0.5}
  lambda: 5.0
  security_distance_m: 0.5
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1.0, security: 1.0}
  transition_s: 0.2
  sensing_range_m: 3.0
  rate_hz: 1000
obstacles:
  - {type: column, name: o1, center_xy_m: [4, 6], radius_m: 0.2}
  - {type: column, name: o2, center_xy_m: [6, 2], radius_m: 0.2}
  - {type: column, name: o3, center_xy_m: [2, 0], radius_m: 0.2}
  - {type: column, name: o4, center_xy_m: [2, 3], radius_m: 0.2}
  - {type: column, name: o5, center_xy_m: [6, 7], radius_m: 0.2}
simulation:
  dt_s: 0.001
  duration_s: 10.0
  dynamics: ideal
  seed: 0
  tolerance_m: 0.05
  start_box: {min_enu_m: [1, -2, 1], max_enu_m: [8, 8, 4]}
