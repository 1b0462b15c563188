# place_node parameters (defaults). Generated from i2p_rec_ros/params.py (python -m i2p_rec_ros.params --yaml);
# edit the declarations there, not this file. Use:
#   ros2 run i2p_rec_ros place_node --ros-args --params-file place_node.yaml -p map_dir:=/path/to/map
# Every parameter is read once at start (read-only); see docs/place_node.md.
/**:
  ros__parameters:
    map_dir: ''                         # Map directory written by `i2p-rec build-map` (required).
    model_path: ''                      # Descriptor model file; '' = the model the map was built with.
    mode: stereo                        # 'stereo' (left/right image_rect + camera_info) or 'mono' (image + camera_info).
    depth_backend: ''                   # Depth back-end; '' = sgbm-fast in mode stereo, mono in mode mono.
    top_k: 10                           # Number of ranked candidates published per frame.
    index: map                          # How the map is searched: 'map' = through the map's persisted index when it has one (`i2p-rec map-index`: FAISS in the map, or a Milvus collection a fleet shares), else exact; 'exact' = every row; 'faiss' / 'milvus' = the persisted index of that backend (the node refuses to start without one).
    describer_runtime: auto             # What runs the describer's networks: 'auto' = onnxruntime (the two networks of the default side by side; a query's descriptor in about a third of torch's time on 2 cores, the same answers) when it imports, else torch; 'onnxruntime' (refuse to start without it); 'torch'.
    check_k: 10                         # BEV check of the first check_k retrieved scans; 0 = off.
    check_radius: 5.0                   # BEV check radius [m]: how far the check may move the answer.
    rerank_k: 10                        # Re-ranking by local-feature matches before the BEV check: the top-1 becomes the one of the first rerank_k retrieved scans whose local features have the most mutual nearest neighbours with the query's that agree on one shift, when it leads by rerank_lead; 0 = off.
    rerank_lead: 25                     # The re-ranking moves the top-1 only to a scan with at least this many more matches than it (of 256 cells; 0 = on any lead).
    sequence_length: 1                  # Sequence matching over the last sequence_length frames; 1 = off.
    sequence_lines: seconds             # What a sequence line's velocity counts.
    frame_id: map                       # frame_id of the published poses (the map frame).
    camera_mount: ''                    # Where the camera sits on the robot; '' = as the mapping camera did (level at base_link: the poses published are the map scans').
    base_frame: base_link               # The robot frame of camera_mount 'tf' (and of the published poses).
    odom_topic: odom                    # Mode mono: the robot's nav_msgs/Odometry (its base_frame in an odometry frame, at 10 Hz or more), the baseline of motion stereo; the camera's place on the robot is camera_mount's ('' there: the camera at base_frame).
    qos: auto                           # Input QoS: 'auto', 'sensor_data' (best effort) or 'reliable'.
    image_transport: raw                # Image topics: 'raw' (sensor_msgs/Image on the image topics) or 'compressed' (sensor_msgs/CompressedImage, JPEG or PNG, on <image topic>/compressed, as image_transport publishes it).
    sync_slop: 0.01                     # Largest left/right stamp difference [s] accepted as one stereo pair.
    sync_queue_size: 5                  # Unpaired stereo images kept per side while waiting for a partner.
    frame_backlog: 4                    # Most complete frames waiting while one is processed; a frame arriving when that many wait pushes out the oldest (counted as dropped).
    max_rate: 0.0                       # Most frames processed per second [Hz]; 0 = no limit.
    pipeline_depth: false               # Estimate the next frame's depth on a thread of its own while the current frame is described, searched and checked: a two-stage pipeline, for a machine with cores to spare.
    publish_best_pose: true             # Publish best_pose (PoseWithCovarianceStamped) for every answered frame.
    initialpose_policy: once            # When an answer goes out on initialpose: 'once' (hand off once, then stay silent until the relocalize service re-arms), 'always' (every frame that passes the gate) or 'never'.
    min_confidence: 0.09                # Least confidence of an answer that counts towards a hand-off (0..1).
    consistency_frames: 3               # Consecutive confident answers that must agree before a hand-off.
    consistency_radius: 20.0            # Largest distance [m] between the answers of one hand-off run.
    min_bev_cells: 400                  # Least number of occupied cells of a query BEV (of 125 x 125).
    publish_bev: false                  # Publish the query BEV as a mono8 debug image on bev.
    diagnostics_period: 1.0             # Seconds between /diagnostics messages.
    warn_period: 5.0                    # Seconds between two warnings about the same input problem.
