"""MAVLink bridge between the mav-ssl vision module and the autopilot (ArduPilot or PX4)."""
