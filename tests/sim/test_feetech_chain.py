"""The Feetech mock's packet format against scservo_sdk's own bytes (the SDK has no checksum
routine to share, so the mock's is checked against what the SDK sends and accepts)."""

from __future__ import annotations

import pytest
from scservo_sdk import COMM_RX_CORRUPT, COMM_SUCCESS, PacketHandler

from speechact.sim.feetech_chain import INST_PING, INST_WRITE, FeetechChain, build_packet, checksum


class WirePort:
    """The lowest seam of scservo_sdk: records what it writes, feeds it what a servo would send."""

    def __init__(self, incoming: bytes = b"") -> None:
        self.is_using = False
        self.sent = bytearray()
        self.incoming = bytearray(incoming)

    def clearPort(self):  # noqa: N802 - SDK method names
        pass

    def writePort(self, packet):  # noqa: N802
        self.sent.extend(packet)
        return len(packet)

    def readPort(self, length):  # noqa: N802
        out, self.incoming = bytes(self.incoming[:length]), self.incoming[length:]
        return out

    def setPacketTimeout(self, packet_length):  # noqa: N802
        pass

    def isPacketTimeout(self):  # noqa: N802
        return not self.incoming


def test_checksum_known_vector():
    assert build_packet(1, INST_PING) == bytes([0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB])
    assert checksum([0xFE, 0x04, 0x03, 0x28, 0x00]) == 0xD2


@pytest.mark.parametrize("end", [0, 1])
def test_instruction_packets_match_what_the_sdk_sends(end):
    ph = PacketHandler(end)
    port = WirePort()
    ph.write2ByteTxOnly(port, 7, 42, 0x1234)
    hi_lo = [0x34, 0x12] if end == 0 else [0x12, 0x34]
    assert bytes(port.sent) == build_packet(7, INST_WRITE, [42, *hi_lo])
    PacketHandler(0)


def test_status_packets_are_accepted_by_the_sdk_and_a_bad_checksum_is_not():
    ph = PacketHandler(0)
    good = build_packet(3, 0, [0x00, 0x08])
    assert ph.read2ByteRx(WirePort(good), 3) == (0x0800, COMM_SUCCESS, 0)
    bad = bytearray(good)
    bad[-1] ^= 0x5A
    assert ph.read2ByteRx(WirePort(bytes(bad)), 3)[1] == COMM_RX_CORRUPT


def test_a_damaged_instruction_gets_no_reply_and_is_counted():
    chain = FeetechChain({1: "sts3215"})  # not started: _handle is the protocol alone
    try:
        pkt = bytearray(build_packet(1, INST_PING))
        pkt[-1] ^= 1
        assert chain._handle(bytes(pkt), 0.0) == [] and chain.counts["bad_checksum_in"] == 1
        assert chain._handle(build_packet(1, INST_PING), 0.0)[0][1] == build_packet(1, 0)
    finally:
        chain.close()
