<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for the robot's processes when the link to the station is slow
     (README "Across machines"). Use with
       FASTRTPS_DEFAULT_PROFILES_FILE=.../config/multihost/fastdds_robot.xml
       RMW_FASTRTPS_PUBLICATION_MODE=AUTO
     It paces the camera writer (/camera/image_raw, or its /compressed) to 6.4 Mbit/s (8000 bytes every
     10 ms): without it a camera that offers more than the link carries fills the
     link's queue, the orientation samples behind it are dropped or delayed, and over a
     10 Mbit/s link not one reliable 320x240 frame got through (measured, README).
     Set max_bytes_per_period to about 60 % of your link's rate x period. Every other
     writer keeps the defaults. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="orientrack_robot" is_default_profile="true">
      <rtps>
        <flow_controller_descriptor_list>
          <flow_controller_descriptor>
            <name>camera_link</name>
            <scheduler>FIFO</scheduler>
            <max_bytes_per_period>8000</max_bytes_per_period>
            <period_ms>10</period_ms>
          </flow_controller_descriptor>
        </flow_controller_descriptor_list>
      </rtps>
    </participant>
    <data_writer profile_name="/camera/image_raw">
      <qos>
        <publishMode>
          <kind>ASYNCHRONOUS</kind>
          <flow_controller_name>camera_link</flow_controller_name>
        </publishMode>
      </qos>
    </data_writer>
    <data_writer profile_name="/camera/image_raw/compressed">
      <qos>
        <publishMode>
          <kind>ASYNCHRONOUS</kind>
          <flow_controller_name>camera_link</flow_controller_name>
        </publishMode>
      </qos>
    </data_writer>
  </profiles>
</dds>
