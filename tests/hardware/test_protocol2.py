"""Protocol 2.0 framing against the packets printed in the ROBOTIS e-manual, byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import protocol2 as p2

DATA = Path(__file__).parents[2].parent / "shared" / "data" / "dynamixel_protocol2_packets" / "packets.json"


@pytest.fixture(scope="module")
def packets() -> dict[str, dict]:
    if not DATA.exists():
        pytest.skip(f"real packet data absent: {DATA}")
    doc = json.loads(DATA.read_text())
    return {p["name"]: {**p, "bytes": bytes.fromhex(p["hex"])} for p in doc["packets"]}


def test_every_packet_crc_and_roundtrip(packets):
    assert len(packets) == 20
    for name, p in packets.items():
        raw = p["bytes"]
        crc = raw[-2] | raw[-1] << 8
        assert p2.crc16(raw[:-2]) == crc, name
        pkt = p2.parse_packet(raw)
        assert p2.build_packet(pkt.servo_id, pkt.instruction, pkt.params) == raw, name
        # the SDK's own table-driven CRC agrees
        assert Protocol2PacketHandler().updateCRC(0, list(raw[:-2]), len(raw) - 2) == crc, name


def test_instruction_builders_match_manual(packets):
    b = {k: v["bytes"] for k, v in packets.items()}
    assert p2.ping(1) == b["ping_id1_instr"]
    assert p2.ping(p2.BROADCAST_ID) == b["ping_broadcast_instr"]
    assert p2.read(1, 132, 4) == b["read_present_position_id1_instr"]
    assert p2.write(1, 116, p2.u32(512)) == b["write_goal_position_512_id1_instr"]
    assert p2.reg_write(1, 104, p2.u32(200)) == b["reg_write_goal_velocity_200_id1"]
    assert p2.action(1) == b["action_id1"]
    assert p2.factory_reset(1, 0x01) == b["factory_reset_except_id_id1"]
    assert p2.reboot(1) == b["reboot_id1"]
    assert p2.clear_multiturn(1) == b["clear_multiturn_id1"]
    assert p2.sync_read(132, 4, [1, 2]) == b["sync_read_present_position_ids_1_2"]
    assert p2.sync_write(116, 4, {1: p2.u32(150), 2: p2.u32(170)}) == b["sync_write_goal_position_id1_150_id2_170"]
    assert p2.bulk_read([(1, 144, 2), (2, 146, 1)]) == b["bulk_read_id1_voltage_id2_temperature"]
    assert p2.bulk_write([(1, 32, p2.u16(160)), (2, 31, bytes([80]))]) == b["bulk_write_id1_maxvolt160_id2_templimit80"]


def test_status_builders_and_parse(packets):
    b = {k: v["bytes"] for k, v in packets.items()}
    for name, sid in (("ping_id1_status", 1), ("ping_id2_status", 2)):
        pkt = p2.parse_packet(b[name])
        assert pkt.is_status and pkt.servo_id == sid and pkt.error == 0
        assert p2.decode_value(pkt.data[:2]) == packets[name].get("model_number", 1030) == 1030
        assert pkt.data[2] == 38
        assert p2.build_status(sid, 0, p2.u16(1030) + bytes([38])) == b[name]
    assert p2.build_status(1, 0) == b["status_ok_id1"]
    for name, sid, size in (
        ("read_present_position_id1_status", 1, 4),
        ("sync_read_id2_status", 2, 4),
        ("bulk_read_id1_status", 1, 2),
        ("bulk_read_id2_status", 2, 1),
    ):
        pkt = p2.parse_packet(b[name])
        assert (pkt.servo_id, pkt.error, len(pkt.data)) == (sid, 0, size), name
        assert p2.decode_value(pkt.data) == packets[name]["value"], name
        assert p2.build_status(sid, 0, p2.encode_value(packets[name]["value"], size)) == b[name]


def test_parse_instruction_fields(packets):
    pkt = p2.parse_packet(packets["write_goal_position_512_id1_instr"]["bytes"])
    assert (pkt.servo_id, pkt.instruction) == (1, p2.INST_WRITE)
    assert p2.decode_value(pkt.params[:2]) == 116 and p2.decode_value(pkt.params[2:]) == 512
    pkt = p2.parse_packet(packets["sync_read_present_position_ids_1_2"]["bytes"])
    assert pkt.servo_id == p2.BROADCAST_ID and pkt.instruction == p2.INST_SYNC_READ
    assert list(pkt.params[4:]) == [1, 2]


def test_stuffing_inserts_fd_and_length_counts_it():
    # Present Position -131073 = 0xFFFDFFFF -> bytes FF FF FD FF: must be stuffed
    data = p2.encode_value(-131073, 4)
    assert data == b"\xff\xff\xfd\xff"
    raw = p2.build_status(1, 0, data)
    body = raw[7:-2]
    assert body == b"\x55\x00\xff\xff\xfd\xfd\xff"
    assert raw[5] | raw[6] << 8 == len(body) + 2
    pkt = p2.parse_packet(raw)
    assert p2.decode_value(pkt.data, signed=True) == -131073
    # same bytes as the SDK's addStuffing + CRC (txPacket framing)
    sdk = Protocol2PacketHandler()
    unstuffed = list(p2.HEADER) + [1, 0, 0, 0x55, 0] + list(data) + [0, 0]
    n = 1 + 1 + len(data) + 2
    unstuffed[5], unstuffed[6] = n & 0xFF, n >> 8
    stuffed = sdk.addStuffing(unstuffed)
    total = (stuffed[5] | stuffed[6] << 8) + 7
    crc = sdk.updateCRC(0, stuffed, total - 2)
    assert bytes(stuffed[: total - 2]) + bytes([crc & 0xFF, crc >> 8]) == raw


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_stuff_unstuff_roundtrip(body):
    s = p2.stuff(body)
    assert p2.unstuff(s) == body
    # no header pattern survives inside a stuffed body
    assert b"\xff\xff\xfd\x00" not in s


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 252), st.integers(0, 255), st.binary(max_size=40))
def test_build_parse_roundtrip_and_sdk_crc(sid, inst, params):
    raw = p2.build_packet(sid, inst, params)
    pkt = p2.parse_packet(raw)
    assert (pkt.servo_id, pkt.instruction, pkt.params) == (sid, inst, params)
    assert Protocol2PacketHandler().updateCRC(0, list(raw[:-2]), len(raw) - 2) == raw[-2] | raw[-1] << 8


def test_parser_resyncs_after_garbage_and_truncation(packets):
    ping = packets["ping_id1_instr"]["bytes"]
    read = packets["read_present_position_id1_instr"]["bytes"]
    parser = p2.PacketParser()
    # garbage, a truncated packet (header + part of a read), then a complete ping
    stream = b"\x00\x12\xff\xfd" + read[:9] + ping
    out = parser.feed(stream[:5]) + parser.feed(stream[5:12]) + parser.feed(stream[12:])
    assert [p.raw for p in out] == [ping]
    assert out[0].crc_ok
    # a packet split byte by byte still arrives whole
    out = []
    for i in range(len(read)):
        out += parser.feed(read[i : i + 1])
    assert [p.raw for p in out] == [read]


def test_parser_flags_bad_crc(packets):
    raw = bytearray(packets["write_goal_position_512_id1_instr"]["bytes"])
    raw[10] ^= 0x01
    out = p2.PacketParser().feed(bytes(raw) + packets["ping_id1_instr"]["bytes"])
    assert [p.crc_ok for p in out] == [False, True]
    with pytest.raises(p2.PacketError, match="CRC"):
        p2.parse_packet(bytes(raw))
