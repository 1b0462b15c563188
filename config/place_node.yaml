# place_node parameters (defaults). Use:
#   ros2 run i2p_rec_ros place_node --ros-args --params-file place_node.yaml -p map_dir:=/path/to/map
# Every parameter is read once at start (read-only); see docs/place_node.md.
/**:
  ros__parameters:
    map_dir: ''                # map directory from `i2p-rec build-map` (required)
    model_path: ''             # descriptor model; '' = the model the map was built with
    mode: stereo               # stereo | mono
    depth_backend: ''          # sgbm | sgbm-fast | mono | mono:PATH | torchscript:PATH | onnx:PATH; '' = sgbm-fast (stereo) / mono (mono)
    top_k: 10                  # ranked candidates per frame
    check_k: 10                # BEV check: re-rank the first check_k candidates (maps with BEVs); 0 = off
    check_radius: 5.0          # [m] the check only moves the answer to a scan this close to the top-1
    sequence_length: 1         # sequence matching over the last N frames (in order); 1 = off
    frame_id: map              # frame of the published poses
    qos: sensor_data           # input QoS: sensor_data (best effort) | reliable
    sync_slop: 0.01            # [s] largest left/right stamp difference of one stereo pair
    sync_queue_size: 5         # unpaired stereo images kept per side
    max_rate: 0.0              # [Hz] most frames processed per second; 0 = no limit
    publish_best_pose: true    # best_pose (PoseWithCovarianceStamped); remap to /initialpose for AMCL
    min_confidence: 0.0        # best_pose only for answers at least this confident (0..1); 0 = every answer
    publish_bev: false         # query BEV as a mono8 debug image on `bev`
    diagnostics_period: 1.0    # [s] between /diagnostics messages
    warn_period: 5.0           # [s] between two warnings about the same input problem
