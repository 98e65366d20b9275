# Parameters of every dmc_mapping node, in the form `ros2 run ... --ros-args --params-file` and
# `dmc-mapping run --params-file` read. Each value is the node's default unless noted.
# A section keyed `/**/<node>` applies to that node in any namespace (`-r __ns:=/robot1`, the launch
# file's namespace); a plain `<node>:` key applies only to a node without one (rcl matches the fully
# qualified name). `/robot1/<node>:` applies in /robot1 only.

# scene_classifier_node: BEGIN
/**/scene_classifier_node:
  ros__parameters:
    # --- inputs (read only: subscribed once at start-up) ---
    image_topic: camera/image_raw         # camera input (relative: follows the namespace)
    image_transport: auto                 # auto (whichever has publishers) | raw | compressed
    max_image_pixels: 8847360             # frames larger than this (4096x2160) are refused before decoding
    odom_topic: odom                      # odometry, used only by min_process_distance
    min_process_distance: 0.0             # m; skip frames closer than this to the last processed one (0: all)
    time_jump_reset_s: 2.0                # s; odometry this much older than the newest restarts the buffer
    # --- reference classes (re-read by ~/reload_classes) ---
    scene_classes_dir: ""                 # folder of <class>/*.png|jpg (dmc-mapping scene-classes BAG --out DIR makes one);
                                          # empty: context off (no example images ship with the package); ~/reload_classes re-reads
    # --- embedding (a change rebuilds the model and re-embeds the references) ---
    backbone: resnet152_imagenet          # resnet152_imagenet (resmem's weights) | torchvision:<arch> | tiny (tests)
    checkpoint_path: ""                   # weights of a torchvision:<arch> backbone (never downloaded)
    head_path: ""                         # head from dmc-mapping train-scene; empty: L2-normalised pooled features
    preprocessing: resmem                 # resmem (shares the trunk pass with memorability_node) | imagenet
    device: auto                          # auto | cpu | cuda | cuda:N
    inference_backend: auto               # auto (OpenVINO on a CPU, torch on CUDA) | torch | openvino | onnxruntime
    precision: auto                       # auto (BF16 where the CPU has it, within budget; else fp32) | fp32 | bf16 | int8
    threads: 0                            # torch intra-op threads (process-wide); 0: torch's default
    # --- classification (runtime-changeable; applies from the next frame) ---
    aggregation: mean_distance            # mean_distance (the paper) | prototype | knn
    knn_k: 3                              # k of the knn vote
    rejection: none                       # none | global (score > rejection_threshold) | per_class (leave-one-out)
    rejection_threshold: 1.0              # distance above which a frame is undefined (rejection: global)
    rejection_percentile: 95.0            # percentile of leave-one-out reference distances (rejection: per_class)
# scene_classifier_node: END

# memorability_node: BEGIN
/**/memorability_node:
  ros__parameters:
    image_topic: camera/image_raw         # camera input (relative: follows the namespace) (read only)
    image_transport: auto                 # auto (whichever has publishers) | raw | compressed
    max_image_pixels: 8847360             # frames larger than this (4096x2160) are refused before decoding
    odom_topic: odom                      # odometry, used only by min_process_distance
    min_process_distance: 0.0             # m; skip frames closer than this to the last processed one (0: all)
    w_memorability: 1.0                   # weight of ResMem in the combined score; 0 switches ResMem off
    w_entropy: 1.0                        # weight of the mean local entropy; 0 switches it off
    w_staticity: 1.0                      # weight of staticity (1 - dynamic-object area); 0 switches it off
    entropy_footprint: disk               # disk | square neighbourhood of the local entropy
    entropy_radius: 4                     # px, on the downscaled grey image
    entropy_size: 128                     # px, longest side the grey image is downscaled to
    detector: hog                         # hog (OpenCV < 5 only) | torchvision (needs detector_weights) | none
    detector_weights: ""                  # weights file of the torchvision detector (never downloaded)
    detector_arch: fasterrcnn_mobilenet_v3_large_320_fpn  # torchvision detection architecture
    detector_score_threshold: 0.5         # torchvision detections below this score are ignored
    hog_stride: 8                         # px between HOG windows
    hog_scale: 1.05                       # HOG pyramid step
    hog_hit_threshold: 0.0                # HOG SVM margin a window must exceed
    hog_max_side: 640                     # px; frames are downscaled to this longest side for HOG
    device: auto                          # auto | cpu | cuda | cuda:N for ResMem and the torchvision detector
    threads: 0                            # torch intra-op threads (process-wide); 0: torch's default
    inference_backend: auto               # auto (OpenVINO on a CPU, torch on CUDA) | torch | openvino | onnxruntime
    precision: auto                       # auto (BF16 where the CPU has it, within budget; else fp32) | fp32 | bf16 | int8
    resmem_checkpoint: ""                 # empty: the resmem package's model.pt (shares the scene trunk)
    time_jump_reset_s: 2.0                # s; odometry this much older than the newest restarts the buffer
# memorability_node: END

# dmc_mapper_node: BEGIN
/**/dmc_mapper_node:
  ros__parameters:
    # --- inputs (read-only: subscribed once at start-up; names are relative to the node's namespace) ---
    image_topic: camera/image_raw             # camera topic; compressed transport reads <topic>/compressed
    image_transport: auto                     # auto (whichever has publishers) | raw (Image) | compressed
    max_image_pixels: 8847360                 # frames larger than this (4096x2160) are refused before decoding
    odom_topic: odom                          # nav_msgs/Odometry, interpolated at each image stamp
    scene_topic: scene_classifier/scene       # per-frame scene results (DiagnosticArray, image stamp)
    memorability_topic: memorability/score    # per-frame memorability results (DiagnosticArray, image stamp)
    scene_classes_topic: scene_classifier/classes  # the classifier's latched state: "context off" = frames do not wait for scene results
    # --- map store (read-only) ---
    map_path: maps/visual_map.db              # SQLite map file, or postgresql://user@host:port/db?map=NAME (docs/fleet.md); committed before announced
    save_path: ""                             # ~/save_map writes a consistent copy here; "": checkpoint map_path
    save_overwrite: false                     # ~/save_map may replace a file at save_path that is not a map
    reset_discards: false                     # ~/reset keeps the old map as <name>.<time>.db unless true
    map_mode: append                          # append: open (or create) and add | create: refuse a non-empty map
    image_format: zstd                        # keyframe image encoding: zstd | png (both lossless) | jpeg
    keyframe_history: 100                     # keyframes a late visual_map/keyframes subscriber receives
    map_queue_size: 100                       # frames waiting for their decision while the map file is busy
    map_busy_timeout_s: 2.0                   # s a keyframe write waits for another process's lock (then map_busy)
    map_frame_policy: auto                    # auto | localize | odometry: a robot joining a map holds keyframes until localized
    map_frame_topic: localizer/map_to_odom    # the localizer's confident corrections that place a joining robot
    map_frame_match_topic: localizer/match    # its matches: each correction's image stamp and matched keyframe
    map_frame_confirmations: 3                # confident matches (at least) the fitted map <- odom must agree with
    map_frame_agreement_m: 1.0                # m within which a match agrees with the fit (and a refinement may move it)
    map_frame_travel_m: 10.0                  # m of driving the agreeing matches must span
    map_frame_heading_stddev_rad: 0.025       # the fit's heading standard deviation at most before it writes
    map_frame_max_held: 200                   # keyframes held meanwhile (the oldest dropped beyond this, counted)
    # --- Algorithm 1 (runtime-changeable; a change applies from the next frame) ---
    strategy: dmc                             # dmc | distance | memorability | context (the paper's baselines)
    undefined_policy: fallthrough             # fallthrough: undefined frames may still be taken | discard: never
    b_mem: -0.5                               # B_mem: s' = s + s*B_mem*mem, -1..1 (negative favours memorable frames)
    threshold_s: 0.38                         # threshold_S: accept for context when s' is below (scene distance)
    threshold_mem: 0.75                       # threshold_mem: accept for memorability above this (0..1) ...
    dist_min: 2.0                             # ... once this many metres were travelled since the last keyframe
    dist_max: 20.0                            # metres without a keyframe after which any frame is taken; 0 = off
    distance_interval: 5.0                    # metres between keyframes of strategy distance
    # --- joining and robustness ---
    join_timeout_s: 2.0                       # wall seconds a frame waits for its results/pose, then is decided
                                              # by the branches it has inputs for (no pose: skipped)
    join_pose_wait_s: 0.1                     # wall seconds a complete frame waits for odometry past its stamp
                                              # before taking the last pose held (lock-step replays need it)
    join_max_frames: 60                       # frames waiting at once; the oldest is decided (or skipped) beyond this
    require_all_results: false                # strict: wait for scene and memorability and skip frames lacking one
    max_future_s: 10.0                        # stamps further ahead of the newest odometry are refused; 0 = off
    max_jump_m: 50.0                          # odometry steps longer than this are skipped as glitches
    time_jump_reset_s: 2.0                    # three stamps this much older than the newest = time restarted (looped bag)
    # --- visualisation ---
    marker_scale: 1.0                         # keyframe sphere diameter (m) on visual_map/markers
# dmc_mapper_node: END

# localizer_node: BEGIN
/**/localizer_node:
  ros__parameters:
    # --- the map ---
    map_path: maps/visual_map.db              # map store to localize against and follow; ~/reload_map re-reads it at once
    map_source: auto                          # read-only; file (map_path) | topics (visual_map/keyframes) | auto: file if map_path exists at start-up
    map_poll_s: 0.5                           # file: seconds between looks for new keyframes, a replaced or reset map
    keyframe_history: 1000                    # read-only; topics: transient-local depth asked of the keyframe topics
    store_descriptors: true                   # write descriptors computed when a map file is loaded whole back into it
    # --- frames (REP 105) and the navigation outputs ---
    map_frame: map                            # frame_id of localizer/pose, parent of map_to_odom (the frame the map's poses were recorded in)
    odom_frame: ""                            # child of map_to_odom; "": the odometry's header frame_id (else odom)
    base_frame: ""                            # the robot frame localizer/pose locates; "": the odometry's child_frame_id (else base_link)
    # publish_tf: left to the node: true where tf2_ros is importable (a full ROS install), else false
    transform_tolerance_s: 0.5                # map->odom on /tf is stamped this far ahead (amcl's transform_tolerance)
    # --- descriptor (a change re-describes the map) ---
    descriptor: patchnorm                     # patchnorm (SeqSLAM thumbnails, no model) | cnn (GeM-pooled backbone)
    patchnorm_width: 64                       # patchnorm thumbnail width (px)
    patchnorm_height: 32                      # patchnorm thumbnail height (px)
    patchnorm_patch: 16                       # patchnorm normalisation patch (px); divides width and height
    patchnorm_clahe: true                     # patchnorm: CLAHE before the thumbnail (chosen on Nordland and the corridor: docs/localization.md)
    cnn_backbone: resnet152_imagenet          # cnn: resnet152_imagenet | torchvision:<arch> | tiny (tests)
    cnn_checkpoint: ""                        # cnn: checkpoint file for torchvision:<arch> (nothing is downloaded)
    cnn_layers: [layer4]                      # cnn: stages pooled and concatenated (layer3, layer4)
    gem_p: 3.0                                # cnn: GeM exponent (1 = average pooling)
    preprocessing: resmem                     # cnn: resmem (shares the memorability pass) | imagenet
    metric: cosine                            # cnn: cosine | euclidean (patchnorm: mean absolute difference)
    pca_dim: 0                                # cnn: PCA fitted on the map (0 = off; file maps only)
    pca_whiten: false                         # cnn: whiten the PCA components
    device: auto                              # cnn: auto | cpu | cuda | cuda:N
    inference_backend: auto                   # cnn: auto (OpenVINO on a CPU, torch on CUDA) | torch | openvino | onnxruntime
    precision: auto                           # cnn: auto (BF16 where the CPU has it, within budget) | fp32 | bf16 | int8
    threads: 0                                # read-only; cnn: torch threads (0 = torch default)
    faiss_threshold: 50000                    # map size from which global single-frame search uses faiss (0 = never)
    faiss_index: sq8                          # faiss candidates: sq8 (8-bit codes) | flat; both re-ranked exactly
    # --- search (runtime-changeable; a change restarts the sequence history) ---
    prior: tracking                           # tracking: route filter on odometry centres the window, its spread enters the pose covariance | none: always global
    window: 100.0                             # candidates around the tracked place (0 = always global)
    window_unit: keyframes                    # keyframes | metres (total window width)
    sequence_length: 1                        # query frames matched as a sequence (1 = single frame)
    velocity_min: 0.8                         # sequence: slowest map advance per query advance
    velocity_max: 1.25                        # sequence: fastest map advance per query advance
    min_margin: 0.5                           # confident when the runner-up is this many score std devs behind
    exclusion: 2                              # keyframes either side of a match ignored for its margin
    contrast_radius: 5                        # sequence: SeqSLAM contrast enhancement radius (keyframes; 0 = off)
    # --- inputs (read-only) ---
    image_topic: camera/image_raw             # camera topic; compressed transport reads <topic>/compressed
    image_transport: auto                     # auto (whichever has publishers) | raw | compressed
    max_image_pixels: 8847360                 # frames larger than this (4096x2160) are refused before decoding
    odom_topic: odom                          # nav_msgs/Odometry: distance travelled moves the window
    pose_stddev_m: 1.0                        # position std dev (m) of the matched keyframe (lane offset, map pose error: a GPS-made map's GPS error); across the route of a confident match; tracking adds the filter's spread along it, without it grows up to x10 as the margin falls
    odom_drift: 0.05                          # position std dev added per metre driven since the query frame
    odom_wait_s: 0.5                          # wall seconds a frame waits for odometry at or past its stamp
    time_jump_reset_s: 2.0                    # odometry this much older than the newest: a restart (looped bag)
# localizer_node: END
