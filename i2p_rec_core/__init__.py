"""i2p_rec core: image -> depth -> points -> BEV -> descriptor -> top-K map poses. Never imports ROS."""
