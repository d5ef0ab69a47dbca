<?xml version="1.0"?>
<!-- hybrid-uav: the one message ArduPilot has no equivalent for, on top of the ardupilotmega dialect. -->
<mavlink>
  <include>ardupilotmega.xml</include>
  <version>3</version>
  <dialect>0</dialect>
  <messages>
    <message id="42200" name="HYBRID_BATTERY_SETPOINT">
      <description>Battery power setpoint for the active DC-DC converter between the flight battery and the generator bus of a hybrid (engine-generator + battery) vehicle. The vehicle holds the last setpoint until a new one arrives.</description>
      <field type="uint8_t" name="target_system">System ID.</field>
      <field type="uint8_t" name="target_component">Component ID.</field>
      <field type="float" name="power_w" units="W">Battery power setpoint; positive discharges the battery into the bus, negative charges it. NaN selects the passive bus (no DC-DC regulation).</field>
    </message>
  </messages>
</mavlink>
