<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for raw camera frames between processes on one host (Fast DDS 2.x, ROS 2 Jazzy).

  Fast DDS's shared-memory transport gives each process a 512 KB segment by default. A frame larger
  than that (640x480 rgb8 is 921 kB) travels as UDP-sized fragments that overflow it, and a
  best-effort frame that misses one fragment is lost: 59 % of a best-effort 640x480 camera's frames
  at 10 Hz never reached a mapper in another process here. With an 8 MB segment every fragment fits
  and none was lost, up to 1280x720 at 30 Hz with four subscribers (docs/streams.md).
  8 MB holds one 1920x1080 rgb8 frame (6.2 MB); raise segment_size for larger frames.

  Enable it in every process of the run, the camera driver's included:
    export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/dmc_mapping/config/fastdds_large_frames.xml
    export FASTDDS_DEFAULT_PROFILES_FILE=$FASTRTPS_DEFAULT_PROFILES_FILE
  (the second is the name newer Fast DDS releases read). Each process maps its own segment in
  /dev/shm: a container needs room for them (Docker's default /dev/shm is 64 MB; see shm-size).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>dmc_mapping_shm</transport_id>
        <type>SHM</type>
        <segment_size>8388608</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>dmc_mapping_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="dmc_mapping_large_frames" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>dmc_mapping_shm</transport_id>
          <transport_id>dmc_mapping_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
