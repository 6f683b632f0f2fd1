# The routed simulation (`cfu-onboard --sim --config config/sim_route.yaml`): an office floor
# (scripts/make_office_world.py), a route from the global planner on its map, CFU-MPPI following it.
lidar:
  mount: {x_m: 0.20, y_m: 0.0, yaw_rad: 0.0}
  stale_after_s: 0.25
actuator:
  actuator:
    protocol: vesc
    max_steer_rad: 0.5236
    max_speed_mps: 2.5
    max_reverse_speed_mps: 0.5  # backing up (recovery); the safety layer's limit below
    vesc: {throttle_mode: rpm, erpm_per_mps: 4000.0, servo_gain_per_rad: 0.9, timeout_s: 0.25}
control:
  rate_hz: 10.0
  controller: cfu-mppi
  goal_tolerance_m: 0.3
  map: config/worlds/office.yaml   # the robot's map: goals get a route from the global planner
  mpc:
    budget: 2048
    horizon_s: 2.0
    dt_s: 0.1
    # Office speed. At 2.5 m/s, 4 of the lockstep seeds 0-9 collided at ~2.2 m/s while plans let the
    # steering jump (+-0.5 rad a cycle, of which the safety layer passed 0.4); planning within the
    # steering rate (control.plan_steer_rate), seeds 0-19 arrive 19 of 20 at 2.5 m/s. At 1.5 m/s
    # 10 of 10 arrive (docs/design.md).
    vehicle: {max_speed_mps: 1.5}
    cost:
      critics:                     # the paper's cost towards the route's lookahead point, plus the route
        - {name: goal_distance, weight: 1.0}
        - {name: obstacle, weight: 100.0, params: {threshold: 0.35, penalty: 2000.0}}
        - {name: dynamic_obstacle, weight: 100.0, params: {margin_m: 0.5, penalty: 2000.0}}  # people's predicted positions
        - {name: terminal, weight: 5.0}
        - {name: path_align, weight: 5.0, params: {point_step: 4}}   # every 4th state (Nav2's trajectory_point_step)
        - {name: path_angle, weight: 2.0, params: {point_step: 4}}
model:
  session:
    providers: [CPUExecutionProvider]
    intra_op_threads: 1
sim:
  world: config/worlds/office.yaml
  start_pose: [1.675, 10.875, -1.8139]
  goal_xy_m: [15.725, 10.975]
  lidar_points_per_rev: 1600
  lidar_max_range_m: 8.0
  time_limit_s: 120.0
safety:
  max_reverse_speed_mps: 0.5    # <= actuator.actuator.max_reverse_speed_mps, >= the VESC's 0.225 m/s floor
log:
  scan_decimation: 1
