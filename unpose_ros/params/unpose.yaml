# Parameters of the UnPose node graph (a ROS 2 parameter file). `unpose launch` gives it to every node;
# with a full ROS install: `ros2 launch launch/unpose.launch.py params:=...`.
# Everything sits under `/**` (each node reads the keys it declares) so that `-p name:=value` on the
# command line overrides this file; node-specific sections would win over `-p`. Names mirror the core configs:
# session.* = unpose_core.session.SessionConfig, session.mapping.* = MappingConfig, session.tracker.* =
# TrackerConfig, session.alignment.* = AlignmentConfig (every scalar field is a parameter; see
# `unpose node NAME --ros-args --log-level debug` or `ros2 param dump`). Parameters are read once at start.
/**:
  ros__parameters:
    stats_period_s: 2.0          # ~/stats (std_msgs/String JSON: counters, drops, timings, peak RSS)
    log_period_s: 30.0           # a stats line in the log
    history_depth: 32            # transient-local history of model, keyframe and pose topics
    inputs:                      # RealSense driver names (align_depth.enable:=true); remap freely
      color: /camera/camera/color/image_raw
      depth: /camera/camera/aligned_depth_to_color/image_raw
      camera_info: /camera/camera/color/camera_info
      mask: /camera/camera/instance_labels     # mono8/mono16 instance labels, 0 = background
      transport: auto            # auto | raw | compressed (compressed = image_transport's compressed/compressedDepth)
      sync_tolerance_ms: 5.0
      sync_queue: 30
      reliable: false            # false = sensor-data QoS (best effort), as camera drivers publish
    session:
      seed: 0
      prior: embedded            # embedded | wonder3d | none
      wonder3d:                  # used when prior: wonder3d; local weights only, never downloaded
        checkpoint: ""           # wonder3d-v1.0 folder (unet/, vae/, image_encoder/, feature_extractor/, scheduler/)
        laplace_path: ""         # fitted last-layer Laplace posterior (safetensors; `unpose wonder3d --fit-laplace`)
        device: auto             # auto (CUDA when present) | cpu | cuda | cuda:1 ...
        steps: 50                # DDIM steps
        vggt_checkpoint: ""      # local VGGT-1B weights (model.safetensors/model.pt or its folder) for the views' geometry; "" = from the normal maps
      use_uncertainty: true
      init_iterations: 40
      first_model_iterations: 5  # the first model goes to tracking after these steps; the rest follow when mapping is idle
      keyframe_iterations: 20
      keyframe_min_angle_deg: 30.0
      keyframe_min_score: 0.5
      keyframe_min_interval_s: 0.5   # at most one keyframe proposal per object per this (stamp time)
      max_keyframes: 40          # real keyframes per object; later candidates are refused (counted)
      identity:                  # which instance ids get a model (unpose_core/pipeline/identity.py)
        stable_frames: 3         # a new id is initialised after this many consecutive frames (segmenter flicker)
        duplicate_iou: 0.5       # a new id overlapping a modelled object's recent mask this much is refused
        recent_s: 2.0
        evict_after_s: 30.0      # forget ids unseen this long (stamp time); their models stay on disk
      model_min_opacity: 0.5
      model_max_points: 6000
      mapping:
        device: cpu
        init_budget: 12000
        densify_budget: 4000
        max_gaussians: 200000
        surface_points: true     # the published geometry follows the measured depth, not the colour fit's shell
        depth_noise:             # sigma(z) = a_m + b_per_m2 z^2 of the depth camera (unpose_core/gaussians/sensor.py)
          a_m: 0.0               # LM-O's Kinect fit; a RealSense D435: a_m 0.001, b_per_m2 0.0025
          b_per_m2: 0.003693
      consistency:               # real views overrule the prior and remove floaters (unpose_core/gaussians/consistency.py)
        remove_hidden: true
        supersede: true

    # prior_node
    min_mask_px: 1500            # smallest mask (pixels) worth initializing from (a tiny first view makes a poor model)
    retry_period_s: 1.0          # after a failed initialization
    prior_retries: 2             # a view the prior cannot be aligned to waits for a later one, this many times
    # prior_node and tracking_node
    objects: [0]                 # object ids to handle; [0] = every id in the labels
    camera_frame: ""             # "" = the images' frame_id
    # mapping_node and tracking_node
    model_dir: ""                # `unpose launch --model-dir` sets it; "" = no persistence
    # mapping_node
    keyframe_window: 0           # 0 = every keyframe in each update
    cloud_min_opacity: 0.5
    candidate_buffer: 16
    # mapping_node and backend_node
    queue_size: 64
    # tracking_node
    world_frame: ""              # e.g. base_link: camera pose looked up on /tf (the whole chain, at each stamp) for pose_world
    publish_tf: true
    estimation: tracking         # tracking | per-frame (every frame registered from the model alone: the benchmark protocol)
    tf_camera_poses: none        # none | guess | exact: camera pose from /tf (world_frame -> camera) as the tracker's start, or as the pose
    tf_rotation_sigma_deg: -1.0  # with guess: how far the TF rotation may be off (deg); the pose is held near it (< 0 = not held)
    relocalization_wait_s: 0.0   # wait for the backend's answer before publishing a lost frame (lockstep replays)
    relocalization_period_s: 1.0
    registration: background     # background | inline: a frame needing a global registration answers RELOCALIZING while it runs
    tracking_threads: 2          # objects of a frame tracked in parallel (1 = one after the other)
    registration_threads: 2      # background registrations at once, one object each (a camera jump loses them all)
    provisional_tracking: true   # track a new object's first-view surface (model_version 0) until its first model comes
    # segmenter_node (`unpose launch --segmenter tabletop`; unpose_core/segmentation/config.py has every field)
    segmenter:
      output: /camera/camera/instance_labels   # mono16 labels, stamp and frame_id of the depth image
      volume:
        min_depth_m: 0.2
        max_depth_m: 2.0         # farther depth is ignored (the room beyond the table)
        use_box: false           # also crop to box_min_m..box_max_m (camera optical frame)
      plane:
        distance_m: 0.012        # table points are within this of the plane; objects start above it
        max_height_m: 0.6
        within_table: true       # only points above the table's outline (not the floor beyond it)
        keep_previous_fraction: 0.9  # refit last frame's plane while it keeps 90 % of its inliers (no search)
        search_every: 30         # ... with a full plane search at least every 30 frames
      cluster:
        voxel_m: 0.006           # Euclidean clustering tolerance (touching 26-neighbour voxels)
        min_pixels: 300          # smaller clusters are noise
        max_extent_m: 0.8        # larger clusters are not tabletop objects
      ids:
        max_centroid_distance_m: 0.06
        min_iou: 0.3
        max_missing_frames: 5    # an object unseen longer than this has left (its id is not reused)
        confirm_frames: 1        # frames a new cluster must be seen before it gets an id in the labels
