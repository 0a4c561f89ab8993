# Six drones on two agent hosts and a ground station, joined by Zenoh routers: the fleet of
# tests/test_netns.py, which runs each host in a network namespace of its own
# (docs/deploy.md has the whole picture). Every machine reads this same file:
#   ground:  gcs launch configs/two_hosts.yaml --remote-agents
#            gcs router --listen tcp/0.0.0.0:7448 --connect tcp/127.0.0.1:7447
#            (7447: the launch's port, or the one in its run directory's zenoh_endpoint.txt)
#   host a:  gcs router --listen tcp/127.0.0.1:7448 --connect tcp/GROUND:7448
#            fleet-agent --config configs/two_hosts.yaml --id 1 --id 2 --id 3 \
#                --connect tcp/127.0.0.1:7448
#   host b:  the same with --id 4 --id 5 --id 6
# With the mock for vehicles, each host runs its part of the fleet:
#   sitl-mock --config configs/two_hosts.yaml --first-instance 0 --count 3   (host a; 3 on b)
# The ring's edges 1-4 and 3-6 cross between the hosts.
#
# Written by `gcs new-fleet --count 6 --formation ring --graph ring --spacing 3
# --start-spacing 1.5 --tf 12 --name two-hosts`, then k_f raised from 1 to 1.2 (what
# `gcs check` asks for to be within 0.1 m at t_f on PX4's response) and a bus section added.
version: 1
fleet:
  name: "two-hosts"
  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
agents:  # start q_i(0); offset v_i of (21): q_vi = q_i + v_i, the slot is c − v_i
  - {id: 1, start_enu_m: [-1.5, -0.75, 3.0], offset_enu_m: [1.5, 2.598, 0.0]}
  - {id: 2, start_enu_m: [0.0, -0.75, 3.0], offset_enu_m: [-1.5, 2.598, 0.0]}
  - {id: 3, start_enu_m: [1.5, -0.75, 3.0], offset_enu_m: [-3.0, 0.0, 0.0]}
  - {id: 4, start_enu_m: [-1.5, 0.75, 3.0], offset_enu_m: [3.0, 0.0, 0.0]}
  - {id: 5, start_enu_m: [0.0, 0.75, 3.0], offset_enu_m: [1.5, -2.598, 0.0]}
  - {id: 6, start_enu_m: [1.5, 0.75, 3.0], offset_enu_m: [-1.5, -2.598, 0.0]}
graph:
  edges: [[1, 2], [1, 4], [2, 3], [3, 6], [4, 5], [5, 6]]
control:
  law: predefined
  avoidance: seed  # the seed's one most urgent obstacle (cheap at any N)
  predefined: {k_f: 1.2, tf_s: 12}
  finite: {k: 0.3}
  lambda: 5.0  # the avoidance's gain (the seed's): 2.0 let a 1,000-drone grid touch
  security_distance_m: 1.0
  agent_ellipsoid: {a_m: 0.5, b_m: 0.5, c_m: 1, security: 1}
  sensing_range_m: 3.0
  rate_hz: 50
  velocity_limits: {max_horizontal_m_s: 3, max_up_m_s: 2, max_down_m_s: 1}
simulation:
  dt_s: 0.005
  duration_s: 22
  dynamics: px4
  tolerance_m: 0.1
bus:
  mode: client  # agents talk to their host's router only (--connect gives it)
  namespace: two-hosts  # the same on every host: the launch and the agents share a key space
vehicles:
  backend: mock
  link: pymavlink
runtime:
  on_exit: land
  start_tolerance_m: 0.3
  goto_speed_m_s: 1.0
  geofence: {min_enu_m: [-8.0, -7.598, -0.5], max_enu_m: [8.0, 7.598, 8.0]}
