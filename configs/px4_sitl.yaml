# configs/paper_predefined_live.yaml on PX4 SITL: the seed's Section 4.2 scenario, 7 vehicles,
# 5 columns, the predefined-time law with k_f = 1, t_f = 20 s at 50 Hz, flown on 7 PX4 SIH
# instances (no Gazebo) instead of the built-in mock. Only the vehicles block differs:
#   gcs px4-sitl start --config configs/px4_sitl.yaml     # given PX4_BIN or PX4_DIR
#   gcs launch configs/px4_sitl.yaml
#   gcs px4-sitl stop
# Instance k (0..6) is agent k+1's vehicle: system id k+1, offboard link udpin 14540+k; the
# launcher puts each instance's home under its agent's start (docs/px4-sitl.md). PX4 SIH's
# simulated GPS puts 0.1-0.3 m of noise under any formation error, so the live run is judged
# with a tolerance above it, 0.4 m (tolerance_floor_m), instead of the simulator's 0.05 m: at
# 0.3 m, two of five 7-vehicle runs hovered at 0.25-0.33 m and never held it for 3 s.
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
  rate_hz: 50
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
  backend: px4_sitl
  link: pymavlink        # or mavsdk: both links fly PX4 SITL
  url: "udpin://127.0.0.1:{port}"
  base_port: 14540
  first_instance: 0
  health_timeout_s: 60.0
  tolerance_floor_m: 0.4
runtime:
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-5, -6, -0.5], max_enu_m: [12, 12, 8]}
