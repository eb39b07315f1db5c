<?xml version="1.0"?>
<!--
  Marine guidance dialect: the wire contract between the guidance service and
  the vehicle (or the SITL plant simulator).

  Message ids live in 52100..59999. They must not collide with any id known to
  ardupilotmega.xml (MAVProxy's default dialect; it includes icarous.xml with
  ids 42000..42999 and others around 50000..52001) or to pymavlink's all.xml,
  so that routers and ground stations that do not know this dialect forward
  our packets raw instead of decoding them as something else.

  Frames and conventions (see protocol/mapping.py for the Python side):
    * The vessel state travels as the standard common.xml ODOMETRY message,
      frame_id = MAV_FRAME_LOCAL_NED, child_frame_id = MAV_FRAME_BODY_FRD.
    * "surge", "sway", "yaw" are the body-frame (FRD) generalised force
      components: surge along body x (forward), sway along body y
      (starboard), yaw moment about body z (down, positive turning to
      starboard).
    * Floats are IEEE-754 float32 on the wire.

  After editing this file run `python -m protocol.generate`.
-->
<mavlink>
  <include>common.xml</include>
  <enums>
    <enum name="GUIDANCE_MODE">
      <description>Operating mode of the guidance service, reported in GUIDANCE_STATUS.mode.</description>
      <entry value="0" name="GUIDANCE_MODE_WAITING_FOR_VEHICLE">
        <description>Idle: no HEARTBEAT has been received from the target vehicle yet. No force setpoints are sent.</description>
      </entry>
      <entry value="1" name="GUIDANCE_MODE_WAITING_FOR_STATE">
        <description>The vehicle is present, but no valid ODOMETRY has been received yet. No force setpoints are sent.</description>
      </entry>
      <entry value="2" name="GUIDANCE_MODE_TRACKING">
        <description>Tracking the reference: force setpoints are computed from valid, fresh vehicle states.</description>
      </entry>
      <entry value="3" name="GUIDANCE_MODE_FAILSAFE">
        <description>The state became invalid or stale, or guidance faulted: setpoints are sent with GUIDANCE_SETPOINT_FLAGS_FAILSAFE set.</description>
      </entry>
    </enum>
    <enum name="GUIDANCE_SETPOINT_FLAGS" bitmask="true">
      <description>Flags of GUIDANCE_FORCE_SETPOINT.flags. Bits not defined here must be zero; a receiver rejects a setpoint with unknown bits set.</description>
      <entry value="1" name="GUIDANCE_SETPOINT_FLAGS_FAILSAFE">
        <description>Failsafe: the receiver applies zero force and zero moment, whatever the surge, sway and yaw fields hold. Senders set those fields to 0.</description>
      </entry>
      <entry value="2" name="GUIDANCE_SETPOINT_FLAGS_CONTEXT">
        <description>The extension fields ref_x .. bhat_yaw hold the guidance context of this tick (for logging); without this bit a receiver ignores them.</description>
      </entry>
      <entry value="4" name="GUIDANCE_SETPOINT_FLAGS_ACTUATORS">
        <description>The guidance allocates: surge, sway and yaw are what the actuator commands of the GUIDANCE_ACTUATOR_SETPOINT with the same seq make (sent just before this message). A vehicle that takes actuator commands applies those (and, if it has none of this seq, holds its last ones); one that allocates for itself applies this force.</description>
      </entry>
    </enum>
    <enum name="GUIDANCE_STATUS_FLAGS" bitmask="true">
      <description>Flags of GUIDANCE_STATUS.flags. Bits not defined here must be zero.</description>
      <entry value="1" name="GUIDANCE_STATUS_FLAGS_ARMED">
        <description>Guidance is armed: it is permitted to command non-zero force.</description>
      </entry>
      <entry value="2" name="GUIDANCE_STATUS_FLAGS_STATE_VALID">
        <description>The most recent vehicle state passed validation and is younger than the service's staleness limit.</description>
      </entry>
      <entry value="4" name="GUIDANCE_STATUS_FLAGS_VEHICLE_CONNECTED">
        <description>A HEARTBEAT from the target vehicle was received within the service's link timeout.</description>
      </entry>
      <entry value="8" name="GUIDANCE_STATUS_FLAGS_SATURATED">
        <description>The most recent force setpoint was clipped to the actuator limits.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="52100" name="GUIDANCE_FORCE_SETPOINT">
      <description>Body-frame (FRD) force and moment setpoint from the guidance service to the vehicle. The receiver rejects a setpoint whose seq is not greater than the last accepted one (stale, out-of-order or duplicated), and one with non-finite or out-of-range values.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp on the sender's clock (UNIX epoch or time since boot / simulation start) when the setpoint was computed.</field>
      <field type="uint64_t" name="state_time_usec" units="us">ODOMETRY.time_usec of the vehicle state this setpoint was computed from (vehicle's clock). Lets the vehicle run in lockstep and measure the round trip.</field>
      <field type="uint8_t" name="target_system">System ID of the vehicle.</field>
      <field type="uint8_t" name="target_component">Component ID of the vehicle (0 for all components).</field>
      <field type="uint32_t" name="seq">Setpoint sequence number, strictly increasing per sender; it does not wrap.</field>
      <field type="float" name="surge" units="N">Force along body x (forward).</field>
      <field type="float" name="sway" units="N">Force along body y (starboard).</field>
      <field type="float" name="yaw" units="N.m">Moment about body z (down); positive turns the bow to starboard.</field>
      <field type="uint8_t" name="flags" enum="GUIDANCE_SETPOINT_FLAGS" display="bitmask">Setpoint flags.</field>
      <extensions/>
      <field type="float" name="ref_x" units="m" invalid="NaN">Guidance context for logging (a vehicle need not read it): reference x (north) of the local NED frame at this tick. Valid only with GUIDANCE_SETPOINT_FLAGS_CONTEXT; NaN otherwise.</field>
      <field type="float" name="ref_y" units="m" invalid="NaN">Reference y (east) of the local NED frame at this tick.</field>
      <field type="float" name="ref_psi" units="rad" invalid="NaN">Reference heading at this tick, continuous (not wrapped).</field>
      <field type="float" name="bhat_surge" units="N" invalid="NaN">Disturbance estimate along body x that this force compensates.</field>
      <field type="float" name="bhat_sway" units="N" invalid="NaN">Disturbance estimate along body y that this force compensates.</field>
      <field type="float" name="bhat_yaw" units="N.m" invalid="NaN">Disturbance estimate about body z that this force compensates.</field>
      <field type="float" name="est_x" units="m" invalid="NaN">The state this force was computed from (the guidance's estimate when it runs a state estimator, else the state as received): x (north) of the local NED frame. Valid only with GUIDANCE_SETPOINT_FLAGS_CONTEXT; NaN when the sender does not say.</field>
      <field type="float" name="est_y" units="m" invalid="NaN">The state this force was computed from: y (east) of the local NED frame.</field>
      <field type="float" name="est_psi" units="rad" invalid="NaN">The state this force was computed from: heading, continuous (not wrapped).</field>
      <field type="float" name="est_u" units="m/s" invalid="NaN">The state this force was computed from: surge velocity.</field>
      <field type="float" name="est_v" units="m/s" invalid="NaN">The state this force was computed from: sway velocity.</field>
      <field type="float" name="est_r" units="rad/s" invalid="NaN">The state this force was computed from: yaw rate.</field>
    </message>
    <message id="52101" name="GUIDANCE_STATUS">
      <description>Health and tracking status of the guidance service, sent periodically to the ground station and the vehicle. A float field that is not available (for example the tracking error before the first valid state) is NaN.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp on the sender's clock (UNIX epoch or time since boot / simulation start).</field>
      <field type="uint8_t" name="mode" enum="GUIDANCE_MODE">Operating mode.</field>
      <field type="uint8_t" name="flags" enum="GUIDANCE_STATUS_FLAGS" display="bitmask">Status flags.</field>
      <field type="float" name="err_x" units="m" invalid="NaN">Tracking error in x (north) of the local NED frame: measured minus reference position.</field>
      <field type="float" name="err_y" units="m" invalid="NaN">Tracking error in y (east) of the local NED frame: measured minus reference position.</field>
      <field type="float" name="err_psi" units="rad" invalid="NaN">Heading tracking error, measured minus reference, wrapped to (-pi, pi].</field>
      <field type="float" name="bhat_surge" units="N" invalid="NaN">Estimated slowly-varying disturbance (bias) force along body x.</field>
      <field type="float" name="bhat_sway" units="N" invalid="NaN">Estimated slowly-varying disturbance (bias) force along body y.</field>
      <field type="float" name="bhat_yaw" units="N.m" invalid="NaN">Estimated slowly-varying disturbance (bias) moment about body z.</field>
      <field type="uint32_t" name="overruns">Number of control ticks since start that missed their deadline.</field>
      <field type="float" name="state_age" units="s" invalid="NaN">Age of the most recent valid vehicle state when this status was sent; NaN if none has been received.</field>
      <field type="uint32_t" name="ticks">Number of control ticks since start.</field>
      <field type="uint32_t" name="rejected">Number of received messages rejected since start (invalid values, wrong frame, stale or out-of-order).</field>
    </message>
    <message id="52102" name="GUIDANCE_ACTUATOR_SETPOINT">
      <description>Per-actuator commands from the guidance service's thrust allocation, sent just before the GUIDANCE_FORCE_SETPOINT of the same seq (which carries the force they make, with GUIDANCE_SETPOINT_FLAGS_ACTUATORS, and the lockstep and staleness rules). Actuators are in the order of the vehicle's actuator file, which both ends load; entries beyond count are NaN. SET_ACTUATOR_CONTROL_TARGET is not used: it has no seq to pair it with its setpoint and no unit for an angle.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp on the sender's clock when the commands were computed (the force setpoint's time_usec).</field>
      <field type="uint8_t" name="target_system">System ID of the vehicle.</field>
      <field type="uint8_t" name="target_component">Component ID of the vehicle (0 for all components).</field>
      <field type="uint32_t" name="seq">The seq of the GUIDANCE_FORCE_SETPOINT these commands belong to.</field>
      <field type="uint8_t" name="count">Number of actuators commanded, 1 to 8.</field>
      <field type="float[8]" name="speed" invalid="NaN">Normalised propeller speed of each actuator in [-1, 1] (negative astern); thrust follows the actuator's map, T = max_forward n^2 ahead, -max_astern n^2 astern.</field>
      <field type="float[8]" name="angle" units="rad" invalid="NaN">A rudder's deflection (positive pushes the stern to starboard) or an azimuth thruster's direction from body x toward body y; 0 for fixed propellers and tunnel thrusters.</field>
    </message>
  </messages>
</mavlink>
