<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS participant profile for RF-Annotate (point FASTRTPS_DEFAULT_PROFILES_FILE at it).

  - Shared memory with 16 MiB segments: the default 512 KiB segment is smaller than one
    640x480 depth image, so large images would fall back to fragmented UDP and best-effort
    subscribers would lose most of them.
  - UDPv4 restricted to the loopback interface: discovery and anything that does not fit in
    shared memory stay on this host.
  - The built-in transports are switched off so that only the two above are used.

  On a robot whose nodes run on several hosts, add the robot's interface to the white list.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>rf_annotate_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>rf_annotate_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="rf_annotate_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>rf_annotate_shm</transport_id>
          <transport_id>rf_annotate_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
