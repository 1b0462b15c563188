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
    check_k: 10                         # BEV check of the first check_k retrieved scans; 0 = off.
    check_radius: 5.0                   # BEV check radius [m]: how far the check may move the answer.
    sequence_length: 1                  # Sequence matching over the last sequence_length frames; 1 = off.
    frame_id: map                       # frame_id of the published poses (the map frame).
    qos: sensor_data                    # Input QoS: 'sensor_data' (best effort) or 'reliable'.
    sync_slop: 0.01                     # Largest left/right stamp difference [s] accepted as one stereo pair.
    sync_queue_size: 5                  # Unpaired stereo images kept per side while waiting for a partner.
    max_rate: 0.0                       # Most frames processed per second [Hz]; 0 = no limit.
    publish_best_pose: true             # Publish best_pose (PoseWithCovarianceStamped).
    min_confidence: 0.0                 # Publish best_pose only for answers at least this confident (0..1).
    publish_bev: false                  # Publish the query BEV as a mono8 debug image on bev.
    diagnostics_period: 1.0             # Seconds between /diagnostics messages.
    warn_period: 5.0                    # Seconds between two warnings about the same input problem.
