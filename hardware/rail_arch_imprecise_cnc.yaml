# The rail-scanning arch of seed 003 on an imprecise CNC: hardware/rail_arch.yaml with 0.3 mm
# (instead of 20 um) positioning and straightness error per station, to show what the pose
# bundle adjustment (rail reconstruct --refine-poses) recovers. Everything else is the same.
# World frame = CNC frame: x along the rail (CNC travel), y across, z up; the rail's foot
# rests on z = 0 and its centre line is y = 0. SI units.
camera:
  # 8 MP USB camera in its 1600x1200 mode; ~60 deg x 47 deg field of view. Intrinsics are
  # those a calibration gives (the pipeline uses them as known).
  K: [[1400.0, 0.0, 799.5], [0.0, 1400.0, 599.5], [0.0, 0.0, 1.0]]
  dist: [-0.06, 0.03, 0.0004, -0.0003, 0.0]
  image_size: [1600, 1200]
arch:
  # Centre of the arch circle above the CNC bed (cameras at 0 and 180 deg look horizontally
  # at this height); the seed's design limits.
  centre_height_m: 0.075
  outer_radius_max_m: 0.40
  inner_radius_min_m: 0.15
  working_distance_min_m: 0.20
  working_distance_max_m: 0.38
cnc:
  start_x_m: 0.0
  travel_m: 0.30
# Imperfections of the real build (1 sigma). The simulator draws the true poses from them;
# the pipeline only ever sees the nominal arch/CNC model above.
errors:
  # Connector 2/3 tolerances of the printed arch: camera centre and pointing per camera.
  camera_position_sigma_m: 0.0003
  camera_rotation_sigma_deg: 0.2
  # Connector 1 (arch on the CNC carriage): common to every camera.
  arch_position_sigma_m: 0.0005
  arch_rotation_sigma_deg: 0.2
  # CNC positioning repeatability along the travel and straightness across it, per station.
  cnc_position_sigma_m: 0.0003
  cnc_straightness_sigma_m: 0.0003
