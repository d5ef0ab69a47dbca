-- hybrid-uav: the companion's battery power setpoint on a real ArduPilot vehicle.
--
-- `companion run` commands the DC-DC converter between the flight battery and the generator bus every control
-- period. ArduPilot has no message for that, so this script (ArduPilot Lua scripting, SCR_ENABLE = 1; copy it to
-- APM/scripts/) takes the setpoint and drives the converter's setpoint input from a servo output:
--
--   * HYBRID_BATTERY_SETPOINT (id 42200, hybrid-uav's dialect: power_w float, target_system, target_component):
--     reaches scripts only on firmware built with that dialect (stock firmware drops a message id it does not know);
--   * NAMED_VALUE_FLOAT named "HBS_SETP" (value = power_w): any firmware (`companion run --battery-transport
--     named-value`).
--
-- power_w > 0 discharges the battery into the bus, < 0 charges it, NaN hands it back to the passive bus.
--
-- A second setpoint, NAMED_VALUE_FLOAT "HBS_GEN" (W at the bus, NaN none): the generator power the converter holds,
-- setting the battery's power itself at its own rate so that the load's changes inside the companion's period go
-- to the battery, not to the engine. Output: SERVOn_FUNCTION = HBS_GSRV_FN (95 = Script2); 0..HBS_GEN_MAX W onto
-- HBS_PWM_MIN..HBS_PWM_MAX us, HBS_PWM_PASS us = none. It acts only with a battery setpoint in force (the converter
-- active) and lapses with it (disarmed, disabled, timed out).
-- Output: SERVOn_FUNCTION = HBS_SRV_FN (94 = Script1); HBS_PWR_MIN..HBS_PWR_MAX W maps linearly onto
-- HBS_PWM_MIN..HBS_PWM_MAX us (clamped); passive is HBS_PWM_PASS us (the converter's "off" input).
-- Safety: passive while disarmed, when HBS_ENABLE = 0, and when no setpoint has come for HBS_TIMEOUT ms (the
-- companion died or the link is gone; one STATUSTEXT says so). Setpoints from another system than HBS_SRC_SYS
-- (0: any) or addressed to another vehicle are ignored. The applied setpoint is reported as NAMED_VALUE_FLOAT
-- "HBS_W" (W, NaN when passive) at 2 Hz.

local PARAM_KEY = 72
local PREFIX = "HBS_"
local MSGID_SETPOINT = 42200
local MSGID_NAMED_VALUE_FLOAT = 251
local NAMED_SETPOINT = "HBS_SETP"
local NAMED_GENERATOR = "HBS_GEN"
local SEVERITY_WARNING, SEVERITY_INFO = 4, 6
local RUN_EVERY_MS = 20
local REPORT_EVERY_MS = 500

assert(param:add_table(PARAM_KEY, PREFIX, 11), "hybrid_battery_setpoint: could not add the HBS_ parameter table")
local function bind(idx, name, default)
  assert(param:add_param(PARAM_KEY, idx, name, default), "hybrid_battery_setpoint: could not add HBS_" .. name)
  return Parameter(PREFIX .. name)
end
local ENABLE = bind(1, "ENABLE", 1)
local PWR_MIN = bind(2, "PWR_MIN", -2000)    -- W at HBS_PWM_MIN (charging)
local PWR_MAX = bind(3, "PWR_MAX", 2000)     -- W at HBS_PWM_MAX (discharging)
local PWM_MIN = bind(4, "PWM_MIN", 1100)
local PWM_MAX = bind(5, "PWM_MAX", 1900)
local PWM_PASS = bind(6, "PWM_PASS", 1000)   -- the converter's passive / off input
local TIMEOUT = bind(7, "TIMEOUT", 1000)     -- ms without a setpoint before going passive
local SRV_FN = bind(8, "SRV_FN", 94)         -- SERVOn_FUNCTION to drive (94..109 = Script1..16)
local SRC_SYS = bind(9, "SRC_SYS", 0)        -- accept setpoints only from this system id (0: any)
local GEN_MAX = bind(10, "GEN_MAX", 4000)    -- W at HBS_PWM_MAX on the generator setpoint's output
local GSRV_FN = bind(11, "GSRV_FN", 95)      -- SERVOn_FUNCTION of the generator setpoint (95 = Script2)
-- the vehicle's own system id: MAV_SYSID since ArduPilot 4.7, SYSID_THISMAV before
local function own_sysid()
  return param:get("MAV_SYSID") or param:get("SYSID_THISMAV") or 1
end

mavlink:init(2, 10)
mavlink:register_rx_msgid(MSGID_SETPOINT)
mavlink:register_rx_msgid(MSGID_NAMED_VALUE_FLOAT)

local setpoint_w = nil          -- last accepted setpoint (nil: passive asked for, or none yet)
local generator_w = nil         -- last accepted generator setpoint (nil: none)
local last_rx_ms = nil          -- when it came
local timed_out = false
local last_report_ms = 0

-- A received message as mavlink:receive_chan hands it over: the bytes of ArduPilot's mavlink_message_t (the C
-- struct, libraries/AP_Scripting/lua_bindings.cpp: checksum (2 bytes), magic, len, incompat_flags, compat_flags,
-- seq, sysid, compid, msgid (3 bytes), then the payload) -> its sender, message id and payload, zero-padded to
-- `size` bytes (MAVLink 2 drops trailing zero bytes of a payload on the wire).
local function frame(msg, size)
  local magic = string.byte(msg, 3)
  if #msg < 12 or (magic ~= 0xFD and magic ~= 0xFE) then
    return nil
  end
  local len, _, _, _, sysid, compid, msgid = string.unpack("<BBBBBBI3", msg, 4)
  local payload = string.sub(msg, 13, 12 + len)
  if #payload < size then
    payload = payload .. string.rep("\0", size - #payload)
  end
  return sysid, compid, msgid, payload
end

local function is_nan(x)
  return x ~= x
end

-- the setpoint of a received frame: (true, power_w or nil for passive, is_generator), or false when it is not for us
local function parse(msg)
  local sysid, _, msgid, payload = frame(msg, 26)
  if sysid == nil then
    return false
  end
  local src = SRC_SYS:get()
  if src > 0 and sysid ~= src then
    return false
  end
  if msgid == MSGID_SETPOINT then
    local power_w, target_system, target_component = string.unpack("<fBB", payload)
    if target_system ~= own_sysid() or (target_component ~= 0 and target_component ~= 1) then
      return false
    end
    if is_nan(power_w) then
      return true, nil
    end
    return true, power_w
  elseif msgid == MSGID_NAMED_VALUE_FLOAT then
    local _, value, name = string.unpack("<I4fc10", payload)
    name = string.gsub(name, "%z+$", "")
    local gen = name == NAMED_GENERATOR
    if name ~= NAMED_SETPOINT and not gen then
      return false
    end
    if is_nan(value) then
      return true, nil, gen
    end
    return true, value, gen
  end
  return false
end

-- power_w clamped to lo..hi (default HBS_PWR_MIN..HBS_PWR_MAX) and mapped onto HBS_PWM_MIN..HBS_PWM_MAX: (pwm, power)
local function pwm_for(power_w, lo, hi)
  lo, hi = lo or PWR_MIN:get(), hi or PWR_MAX:get()
  local p = math.max(lo, math.min(hi, power_w))
  local u = (hi > lo) and (p - lo) / (hi - lo) or 0.5
  return math.floor(PWM_MIN:get() + u * (PWM_MAX:get() - PWM_MIN:get()) + 0.5), p
end

local function update()
  local now = millis():toint()
  while true do
    local msg = mavlink:receive_chan()
    if msg == nil then
      break
    end
    local ok, power_w, gen = parse(msg)
    if ok and gen then
      generator_w = power_w
    elseif ok then
      setpoint_w, last_rx_ms = power_w, now
      if timed_out then
        timed_out = false
        gcs:send_text(SEVERITY_INFO, "HBS: battery setpoints again")
      end
    end
  end
  if last_rx_ms ~= nil and not timed_out and now - last_rx_ms > TIMEOUT:get() then
    timed_out = true
    setpoint_w, generator_w = nil, nil
    gcs:send_text(SEVERITY_WARNING, "HBS: no battery setpoint, converter passive")
  end
  local applied = nil
  local pwm = math.floor(PWM_PASS:get())
  if ENABLE:get() > 0 and arming:is_armed() and setpoint_w ~= nil then
    pwm, applied = pwm_for(setpoint_w)
  end
  SRV_Channels:set_output_pwm(math.floor(SRV_FN:get()), pwm)
  local gpwm = math.floor(PWM_PASS:get())
  if applied ~= nil and generator_w ~= nil then
    gpwm = pwm_for(generator_w, 0, GEN_MAX:get())
  end
  SRV_Channels:set_output_pwm(math.floor(GSRV_FN:get()), gpwm)
  if now - last_report_ms >= REPORT_EVERY_MS then
    last_report_ms = now
    gcs:send_named_float("HBS_W", applied or (0 / 0))
  end
  return update, RUN_EVERY_MS
end

return update()
