<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for large PointCloud2 traffic on one machine.
     Select with: export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix rangereg_ros)/share/rangereg_ros/config/fastdds_large_clouds.xml
     The default shared-memory segment is too small for ~2 MB clouds, so best-effort (sensor-data)
     readers drop fragmented samples; a 32 MB segment plus loopback-only UDP delivers them all. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rangereg_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
