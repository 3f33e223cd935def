<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant defaults for the flexmpc graph (loaded through FASTRTPS_DEFAULT_PROFILES_FILE
  by `flexmpc run` when the user has not named a profile file of their own).

  Why: with Fast DDS's defaults (participant announcements every 3 s, lease 20 s) a node that joins
  a running graph waited 0 to 2.6 s for its first message on this host (5 fresh joins measured),
  and a node restarted after a kill -9 up to 2.2 s. With announcements every 0.5 s and a burst of
  initial ones, fresh joins took at most 0.24 s. A dead participant is dropped after 4 s instead of
  20 s. rmw_fastrtps applies ROS_AUTOMATIC_DISCOVERY_RANGE (transports, initial peers) on top of
  this profile, so localhost-only discovery is unchanged. See docs/design.md, "Discovery".
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="flexmpc_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>4</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          <initialAnnouncements>
            <count>10</count>
            <period><sec>0</sec><nanosec>50000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
