<?xml version="1.0" encoding="UTF-8" ?>
<!-- orientrack_ros nodes: participants announce themselves every 0.5 s (Fast DDS default 3 s).
     A participant that starts after one of our nodes ignores the node's immediate answer
     to its first announcement and learns of the node only from its next periodic one, so
     this bounds that wait by 0.5 s. Used only when no Fast DDS profile of yours is set
     (FASTRTPS_DEFAULT_PROFILES_FILE, FASTDDS_DEFAULT_PROFILES_FILE,
     DEFAULT_FASTRTPS_PROFILES.xml); ORIENTRACK_FASTDDS_PROFILE=0 turns it off. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="orientrack_ros" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
