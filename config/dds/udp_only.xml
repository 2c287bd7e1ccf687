<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for wimu_ros across machines: UDPv4 only, no shared memory.

  Without it Fast DDS also offers shared-memory locators, which two "hosts" that
  share one kernel (network namespaces, containers) would use behind the
  network's back. On real separate machines it changes nothing but makes the
  transport explicit. Use with
    export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/wimu_ros/config/dds/udp_only.xml
  together with ROS_AUTOMATIC_DISCOVERY_RANGE and ROS_STATIC_PEERS (docs/MULTI_HOST.md).
  To bind DDS to one interface only, add inside the transport descriptor:
    <interfaceWhiteList><address>192.168.50.10</address></interfaceWhiteList>
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>wimu_udpv4</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="wimu_udp_only" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>wimu_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
