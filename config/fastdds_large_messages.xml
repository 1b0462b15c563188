<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for large sensor messages (a 1242x375 rgb8 Image is 1.4 MB; the default
  shared-memory segment is 512 KB, so most best-effort images are lost without this).
  Use:  export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/i2p_rec_ros/config/fastdds_large_messages.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_local</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="i2p_rec_large_messages" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_local</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
