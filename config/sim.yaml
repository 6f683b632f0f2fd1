# The simulated robot (`cfu-onboard --sim`): the real runtime against the protocol fakes.
# The LiDAR port, Vicon address and CAN channel are replaced by the fakes' at run time.
# yaml-language-server: $schema=robot.schema.json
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
  # The plan in its own process, polling between plans (onboard/planproc.py): the world's fakes run
  # in a third process, and the plan's core never idles, so the cycle measures the robot's plans
  # (the summary compares them with the same plans replayed back to back).
  plan_process: true
  plan_busy_wait: true
  goal_tolerance_m: 0.3
  # The robot's map: the goal gets a route from the global planner, as on a mapped floor. Routed,
  # 16 of 16 lockstep seeds arrive (6.8-7.3 s); towards the goal alone too (6.3-7.6 s), where the
  # 2 s horizon once steered 2 of 16 into the S-turn's first wall (docs/design.md).
  map: config/worlds/s_turn.yaml
  mpc:
    budget: 2048
    horizon_s: 2.0               # 20 steps; the sampler was trained for 1.2 s (operational scaling)
    dt_s: 0.1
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
  world: config/worlds/s_turn.yaml
  start_pose: [1.0, 1.0, 0.6]
  goal_xy_m: [9.0, 1.5]
  lidar_points_per_rev: 1600
  lidar_max_range_m: 30.0      # the S2's DenseBoost range; no return beyond (docs/safety.md)
  time_limit_s: 60.0
  # People (cfu.crowd, docs/crowds.md) in --sim and --sim --lockstep: a track file replayed, or the
  # social force generator (density_per_m2 > 0); nobody by default. Their clock starts with the first
  # control cycle; a contact with the robot moving (> 0.1 m/s) ends the run (outcome "contact");
  # summary.json has the contacts, min gap and time stopped, trajectory.png their paths.
  # crowd:
  #   tracks: ""                 # t_s,id,x_m,y_m[,radius_m]; placed by tracks_time_offset_s, tracks_offset_xy_m, tracks_rotation_deg
  #   density_per_m2: 0.1
  #   reactive: true
  #   area_m: [x_min, y_min, x_max, y_max]   # map frame, where people walk
  #   flow: crossing             # or random
  #   flow_axis_deg: 90.0
  #   seed: 0
safety:
  max_reverse_speed_mps: 0.5    # <= actuator.actuator.max_reverse_speed_mps, >= the VESC's 0.225 m/s floor
log:
  scan_decimation: 1
