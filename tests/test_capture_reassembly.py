"""capture.py recovers each TCP direction's byte stream exactly (order, retransmission, overlap, gaps,
sequence wrap-around, port reuse), one chunk per UDP datagram (IPv4 fragments joined), from pcap and
pcapng files with several link layers, and passes raw files through."""

from __future__ import annotations

import io
import random
import struct

import dpkt
import pytest

from dse_stream.c37118.capture import CaptureError, CaptureReader, Flow

PMU = ("10.0.0.2", 4712)
PDC = ("10.0.0.1", 50000)


def _ip(src: str, dst: str, payload, proto: int) -> dpkt.ip.IP:
    return dpkt.ip.IP(
        src=bytes(map(int, src.split("."))),
        dst=bytes(map(int, dst.split("."))),
        p=proto,
        data=payload,
        ttl=64,
    )


def _tcp(src, dst, seq: int, data: bytes = b"", flags: int = dpkt.tcp.TH_ACK) -> bytes:
    seg = dpkt.tcp.TCP(sport=src[1], dport=dst[1], seq=seq, ack=1, flags=flags, data=data)
    return bytes(_ip(src[0], dst[0], seg, dpkt.ip.IP_PROTO_TCP))


def _udp(src, dst, data: bytes) -> bytes:
    return bytes(
        _ip(src[0], dst[0], dpkt.udp.UDP(sport=src[1], dport=dst[1], data=data), dpkt.ip.IP_PROTO_UDP)
    )


def _ether(ip_bytes: bytes) -> bytes:
    return bytes(dpkt.ethernet.Ethernet(src=b"\x02" * 6, dst=b"\x04" * 6, type=0x0800, data=ip_bytes))


def _pcap(packets: list[bytes], linktype: int = dpkt.pcap.DLT_EN10MB, wrap=_ether) -> io.BytesIO:
    buf = io.BytesIO()
    writer = dpkt.pcap.Writer(buf, linktype=linktype)
    for i, pkt in enumerate(packets):
        writer.writepkt(wrap(pkt), ts=1_700_000_000 + i * 0.01)
    buf.seek(0)
    return buf


def _streams(source) -> dict[Flow, bytes]:
    out: dict[Flow, bytearray] = {}
    for chunk in CaptureReader(source):
        out.setdefault(chunk.flow, bytearray()).extend(chunk.data)
    return {k: bytes(v) for k, v in out.items()}


def _segments(payload: bytes, isn: int, sizes: list[int]) -> list[tuple[int, bytes]]:
    segs, pos = [], 0
    for n in sizes:
        segs.append(((isn + pos) % 2**32, payload[pos : pos + n]))
        pos += n
    assert pos == len(payload)
    return segs


def test_tcp_stream_is_rebuilt_from_shuffled_duplicated_and_overlapping_segments() -> None:
    rng = random.Random(7)
    payload = bytes(rng.randrange(256) for _ in range(5000))
    isn = 2**32 - 1500  # the sequence number wraps around inside the stream
    segs = _segments(payload, isn + 1, [100, 700, 1, 1460, 239, 1000, 1500])
    packets = [_tcp(PMU, PDC, isn, flags=dpkt.tcp.TH_SYN | dpkt.tcp.TH_ACK)]
    order = segs[:]
    rng.shuffle(order)
    order += [segs[2], segs[0]]  # plain retransmissions
    # an overlapping retransmission: the second half of segment 3 and the first half of segment 4
    s3, s4 = segs[3], segs[4]
    order.insert(3, ((s3[0] + 700) % 2**32, s3[1][700:] + s4[1][:100]))
    packets += [_tcp(PMU, PDC, seq, data) for seq, data in order]
    reader = CaptureReader(_pcap(packets))
    chunks = list(reader)
    assert b"".join(c.data for c in chunks) == payload
    offsets = [c.stream_offset for c in chunks]
    assert offsets == sorted(offsets) and all(c.gap == 0 for c in chunks)
    assert reader.stats.retransmitted_bytes >= len(segs[2][1]) + len(segs[0][1])
    assert reader.stats.out_of_order_segments > 0 and reader.stats.gaps == 0


def test_both_directions_and_port_reuse_are_separate_flows() -> None:
    a, b, c = b"AAAA" * 10, b"bbbb" * 5, b"CCCC" * 3
    packets = [
        _tcp(PDC, PMU, 1000, flags=dpkt.tcp.TH_SYN),
        _tcp(PMU, PDC, 5000, flags=dpkt.tcp.TH_SYN | dpkt.tcp.TH_ACK),
        _tcp(PDC, PMU, 1001, b),
        _tcp(PMU, PDC, 5001, a),
        _tcp(PMU, PDC, 5001 + len(a), b"", dpkt.tcp.TH_FIN | dpkt.tcp.TH_ACK),
        # the same port pair again: a new connection with a new ISN
        _tcp(PMU, PDC, 90000, flags=dpkt.tcp.TH_SYN | dpkt.tcp.TH_ACK),
        _tcp(PMU, PDC, 90001, c),
    ]
    streams = _streams(_pcap(packets))
    assert streams[Flow("tcp", PMU, PDC, 0)] == a
    assert streams[Flow("tcp", PDC, PMU, 0)] == b
    assert streams[Flow("tcp", PMU, PDC, 1)] == c
    assert str(Flow("tcp", PMU, PDC, 1)) == "tcp 10.0.0.2:4712 > 10.0.0.1:50000 #1"


def test_a_segment_missing_from_the_capture_is_reported_as_a_gap() -> None:
    payload = bytes(range(256)) * 8
    segs = _segments(payload, 1, [512, 512, 512, 512])
    packets = [_tcp(PMU, PDC, seq, data) for i, (seq, data) in enumerate(segs) if i != 1]
    reader = CaptureReader(_pcap(packets))
    chunks = list(reader)
    assert b"".join(c.data for c in chunks) == payload[:512] + payload[1024:]
    gapped = [c for c in chunks if c.gap]
    assert len(gapped) == 1 and gapped[0].gap == 512 and gapped[0].stream_offset == 1024
    assert reader.stats.gaps == 1 and reader.stats.gap_bytes == 512


def test_capture_starting_mid_connection_uses_the_first_sequence_number_seen() -> None:
    packets = [_tcp(PMU, PDC, 123456, b"xyz"), _tcp(PMU, PDC, 123459, b"uvw")]
    assert _streams(_pcap(packets)) == {Flow("tcp", PMU, PDC): b"xyzuvw"}


def test_udp_gives_one_chunk_per_datagram_on_any_port_with_packet_numbers() -> None:
    src, dst = ("10.0.0.2", 40713), ("10.0.0.1", 4712)
    datagrams = [b"first", b"second", b"third"]
    chunks = list(CaptureReader(_pcap([_udp(src, dst, d) for d in datagrams])))
    assert [c.data for c in chunks] == datagrams
    assert [c.packet for c in chunks] == [1, 2, 3]
    assert all(c.flow == Flow("udp", src, dst) for c in chunks)
    assert chunks[1].time == pytest.approx(1_700_000_000.01)


def test_fragmented_ipv4_udp_datagram_is_joined() -> None:
    src, dst = ("10.0.0.2", 4713), ("10.0.0.1", 4712)
    data = bytes(random.Random(1).randrange(256) for _ in range(3000))
    whole = dpkt.udp.UDP(sport=src[1], dport=dst[1], data=data)
    udp_bytes = bytes(whole)
    pieces = []
    for off in range(0, len(udp_bytes), 1480):
        part = udp_bytes[off : off + 1480]
        ip = _ip(src[0], dst[0], part, dpkt.ip.IP_PROTO_UDP)
        ip.id = 77
        ip.offset = off // 8
        ip.mf = 1 if off + 1480 < len(udp_bytes) else 0
        pieces.append(bytes(ip))
    pieces.reverse()  # arrival order does not matter
    reader = CaptureReader(_pcap(pieces))
    chunks = list(reader)
    assert [c.data for c in chunks] == [data]
    assert reader.stats.ip_fragments == len(pieces)


def test_pcapng_and_linux_cooked_and_raw_ip_link_layers() -> None:
    src, dst = ("10.0.0.2", 4713), ("10.0.0.1", 4712)
    pkt = _udp(src, dst, b"payload")

    ng = io.BytesIO()
    writer = dpkt.pcapng.Writer(ng)
    writer.writepkt(_ether(pkt), ts=1_700_000_000.5)
    ng.seek(0)
    ng_reader = CaptureReader(ng)
    assert [c.data for c in ng_reader] == [b"payload"] and ng_reader.kind == "pcapng"

    def sll(ip_bytes: bytes) -> bytes:
        return struct.pack(">HHH8sH", 0, 1, 6, b"\x02" * 6 + b"\0\0", 0x0800) + ip_bytes

    assert [c.data for c in CaptureReader(_pcap([pkt], dpkt.pcap.DLT_LINUX_SLL, sll))] == [b"payload"]
    assert [c.data for c in CaptureReader(_pcap([pkt], dpkt.pcap.DLT_RAW, lambda p: p))] == [b"payload"]


def test_unknown_link_layer_is_a_clear_error() -> None:
    with pytest.raises(CaptureError, match="link-layer type 105"):
        list(CaptureReader(_pcap([b"\0" * 40], 105, lambda p: p)))


def test_raw_file_is_passed_through_in_order(tmp_path) -> None:
    data = bytes(random.Random(3).randrange(256) for _ in range(200_000))
    path = tmp_path / "stream.bin"
    path.write_bytes(data)
    reader = CaptureReader(path)
    chunks = list(reader)
    assert reader.kind == "raw"
    assert b"".join(c.data for c in chunks) == data
    assert [c.stream_offset for c in chunks] == list(range(0, len(data), 65536))
    assert all(c.flow == Flow("file") for c in chunks)
