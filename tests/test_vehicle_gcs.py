"""Ground-station details of the PX4 personality, with pymavlink as the client against a real
``giveway sim-bridge`` process: MAVProxy's ``takeoff``, long STATUSTEXTs, MAVLink FTP."""

from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.mavftp import MAVFTP, FtpError
from test_vehicle_mavlink import WAIT_S, vehicle1  # noqa: F401 - the fixture

pytestmark = pytest.mark.bench

_M = mavlink2
HOME_ALT_M = 488.0  # sim-bridge's default home altitude (AMSL)


def _texts(client, pred, timeout_s=WAIT_S) -> list:
    """STATUSTEXTs until ``pred(list_so_far)`` holds or the deadline passes."""
    got: list = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not pred(got):
        got += [m for m in client.pump(0.05) if m.get_type() == "STATUSTEXT"]
    return got


def test_mavproxy_takeoff_3_climbs_to_the_minimum_altitude_as_px4_does(vehicle1):  # noqa: F811
    # MAVProxy's `takeoff 3` sends NAV_TAKEOFF with param7 = 3; PX4 reads param7 as AMSL,
    # so 3 m is far below home and it flies MIS_TAKEOFF_ALT, saying so (takeoff.cpp).
    _, c = vehicle1
    ack = c.command(1, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                    float("nan"), 3.0)
    assert ack is not None and ack.result == _M.MAV_RESULT_ACCEPTED, ack
    texts = _texts(c, lambda got: any("takeoff altitude" in m.text for m in got))
    said = [m for m in texts if "takeoff altitude" in m.text]
    assert said and said[0].text == "Using minimum takeoff altitude: 2.50 m", texts
    assert said[0].severity == _M.MAV_SEVERITY_CRITICAL
    assert not [m for m in texts if "denied" in m.text], [m.text for m in texts]
    # An AMSL altitude above home + MIS_TAKEOFF_ALT is taken as given.
    ack = c.command(1, _M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                    float("nan"), HOME_ALT_M + 5.0)
    assert ack.result == _M.MAV_RESULT_ACCEPTED
    texts = _texts(c, lambda got: any("TAKEOFF to" in m.text for m in got))
    assert any(m.text == "Mode: TAKEOFF to 5.0 m" for m in texts), [m.text for m in texts]


def test_a_long_statustext_arrives_in_chunks_that_join_to_the_whole_text(vehicle1):  # noqa: F811
    # A refused PARAM_SET explains itself in more than 50 characters.
    from sim_bridge.px4.params import MAV_PARAM_TYPE_REAL32, pack_param

    _, c = vehicle1
    c.conn.mav.param_set_send(1, 1, b"MPC_XY_VEL_I_ACC",
                              pack_param(12345.5, MAV_PARAM_TYPE_REAL32), MAV_PARAM_TYPE_REAL32)
    texts = _texts(c, lambda got: any(m.id != 0 and len(m.text) < 50 for m in got))
    chunks = [m for m in texts if m.id != 0]
    assert len(chunks) >= 2, [(m.id, m.chunk_seq, m.text) for m in texts]
    assert len({m.id for m in chunks}) == 1
    assert [m.chunk_seq for m in chunks] == list(range(len(chunks)))
    assert all(len(m.text) == 50 for m in chunks[:-1]) and len(chunks[-1].text) < 50
    whole = "".join(m.text for m in chunks)
    assert whole == "MPC_XY_VEL_I_ACC must be in [0.0, 60.0], got 12345.5", whole
    # A second long text gets a new id, so a receiver never mixes the two.
    c.conn.mav.param_set_send(1, 1, b"MPC_XY_VEL_I_ACC",
                              pack_param(23456.5, MAV_PARAM_TYPE_REAL32), MAV_PARAM_TYPE_REAL32)
    again = _texts(c, lambda got: any(m.id != 0 and len(m.text) < 50 for m in got))
    assert {m.id for m in again if m.id != 0} - {chunks[0].id}


def test_ftp_is_refused_at_once_so_a_parameter_fetch_falls_back(vehicle1):  # noqa: F811
    # MAVProxy and pymavlink's MAVFTP open @PARAM/param.pck first; a NAK (file not found)
    # lets them fall back to PARAM_REQUEST_LIST now instead of after their FTP timeout.
    _, c = vehicle1
    ftp = MAVFTP(c.conn, 1, 1)
    timeout_s = 10.0
    t0 = time.monotonic()
    ftp.cmd_get(["@PARAM/param.pck"])
    ret = ftp.process_ftp_reply("OpenFileRO", timeout=timeout_s)
    assert ret.error_code == FtpError.FileNotFound, ret.error_code
    assert time.monotonic() - t0 < timeout_s  # answered, not timed out
    # Housekeeping is acknowledged; the vehicle keeps answering the parameter protocol.
    c.conn.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    assert c.wait(lambda m: m.get_type() == "PARAM_VALUE"
                  and m.param_id == "MIS_TAKEOFF_ALT") is not None
