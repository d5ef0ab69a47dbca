-- hybrid-uav: the plant's flight battery into ArduPilot's scripting battery monitor (`sitl ardupilot --physics
-- plant`).
--
-- Our physics server (sitl/json_physics.py) writes one line every 20 ms of simulated time to a serial port set to
-- SERIALn_PROTOCOL 28 (scripting): "PB,<volts>,<amps>,<mAh drawn>,<remaining %>\n" (amps > 0 discharging). This
-- script reads the newest whole line and hands it to battery:handle_scripting for the monitor instance that has
-- BATTn_MONITOR 29 (scripting): PB_INSTANCE below, 0 = BATT_. The build of record's JSON backend does not read a
-- battery from the physics' reply; this is the way in. Stale lines are dropped: only the newest counts.

local PB_INSTANCE = 0
local RUN_EVERY_MS = 10
local NUMBER = "([%d%.%-eE+]+)"
local LINE = "^" .. NUMBER .. "," .. NUMBER .. "," .. NUMBER .. "," .. NUMBER .. "$"

local port = serial:find_serial(0)
assert(port ~= nil, "plant_battery: no serial port with SERIALn_PROTOCOL 28")
port:begin(115200)
port:set_flow_control(0)

local pending = ""

local function update()
  local n = port:available():toint()
  if n > 0 then
    local chunk = port:readstring(n)
    if chunk ~= nil then
      pending = pending .. chunk
    end
    local newest = nil
    local pos = 1
    while true do
      local s, e, body = string.find(pending, "PB,([^\n]*)\n", pos)
      if s == nil then
        break
      end
      newest, pos = body, e + 1
    end
    pending = string.sub(pending, pos)
    if #pending > 512 then
      pending = ""          -- no line end in sight: resynchronise on the next one
    end
    if newest ~= nil then
      local v, a, mah, pct = string.match(newest, LINE)
      if v ~= nil then
        local state = BattMonitorScript_State()
        state:healthy(true)
        state:voltage(tonumber(v))
        state:current_amps(tonumber(a))
        state:consumed_mah(tonumber(mah))
        state:capacity_remaining_pct(math.floor(tonumber(pct) + 0.5))
        state:temperature(25)
        battery:handle_scripting(PB_INSTANCE, state)
      end
    end
  end
  return update, RUN_EVERY_MS
end

return update()
