"""Autopilot profiles against the autopilots' published encodings."""
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from firmware_bridge.profiles import ArduPilotProfile, PX4Profile, profile_for_heartbeat


def test_px4_custom_mode_values_match_px4s_encoding():
    # px4_custom_mode.h: union { struct { uint16 reserved; uint8 main_mode; uint8 sub_mode; }; uint32 data; }
    # Known values as ground stations show them: POSCTL 196608, AUTO.LOITER 50593792.
    assert PX4Profile.custom_mode("POSCTL") == 196608
    assert PX4Profile.custom_mode("AUTO.LOITER") == 50593792
    px4 = PX4Profile()
    for name in ("POSCTL", "AUTO.LOITER", "AUTO.PRECLAND", "AUTO.LAND", "OFFBOARD", "AUTO.TAKEOFF"):
        raw = struct.unpack("<I", struct.pack("<HBB", 0, *PX4_MAIN_SUB[name]))[0]
        assert PX4Profile.custom_mode(name) == raw
        assert px4.mode_name(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, raw) == name
    assert px4.set_mode_params("AUTO.PRECLAND")[:3] == (1.0, 4.0, 9.0)


PX4_MAIN_SUB = {"POSCTL": (3, 0), "AUTO.LOITER": (4, 3), "AUTO.PRECLAND": (4, 9), "AUTO.LAND": (4, 6),
                "OFFBOARD": (6, 0), "AUTO.TAKEOFF": (4, 2)}


def test_px4_parameters_travel_bytewise():
    px4 = PX4Profile()
    enc = px4.encode_param(5, M.MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", enc) == b"\x05\x00\x00\x00"
    assert px4.decode_param(enc, M.MAV_PARAM_TYPE_INT32) == 5
    neg = px4.encode_param(-2, M.MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", neg) == struct.pack("<i", -2)
    assert px4.encode_param(0.25, M.MAV_PARAM_TYPE_REAL32) == 0.25


def test_ardupilot_parameters_are_c_cast_and_modes_are_copter_numbers():
    ap = ArduPilotProfile()
    assert ap.encode_param(5, M.MAV_PARAM_TYPE_INT8) == 5.0
    assert ap.set_mode_params("GUIDED")[:2] == (1.0, 4.0)
    assert ap.set_mode_params("BRAKE")[:2] == (1.0, 17.0)
    assert ap.mode_name(0, 9) == "LAND" and ap.mode_name(0, 5) == "LOITER"
    assert ap.landing_target_frame == M.MAV_FRAME_BODY_FRD
    assert PX4Profile.landing_target_frame == M.MAV_FRAME_LOCAL_NED
    with pytest.raises(ValueError, match="unknown ArduPilot"):
        ap.set_mode_params("AUTO.LOITER")


def test_profile_selection_from_the_heartbeat():
    assert isinstance(profile_for_heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_HEXAROTOR), ArduPilotProfile)
    assert isinstance(profile_for_heartbeat(M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_QUADROTOR), PX4Profile)
    with pytest.raises(ValueError, match="multirotor"):
        profile_for_heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_FIXED_WING)
    with pytest.raises(ValueError, match="unsupported autopilot"):
        profile_for_heartbeat(M.MAV_AUTOPILOT_GENERIC, M.MAV_TYPE_QUADROTOR)


def test_stream_rate_overrides_are_checked():
    p = ArduPilotProfile(stream_rates_hz={"ATTITUDE": 100.0})
    assert {s.name: s.rate_hz for s in p.streams}["ATTITUDE"] == 100.0
    with pytest.raises(ValueError, match="unknown stream"):
        ArduPilotProfile(stream_rates_hz={"ATTITUDES": 1.0})
