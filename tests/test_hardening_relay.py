"""The relay against hostile input, on real sockets (#18): each refusal is one clear answer, and
the server goes on serving everyone else. docs/limits.md names the test of each limit."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import os
import socket
import ssl
import struct

import aiohttp
import pytest
from aioquic.asyncio import connect
from aioquic.quic.events import ConnectionTerminated, StreamDataReceived
from aioquic.quic.packet import QuicErrorCode

from test_streaming_server import (  # noqa: F401  (tls: fixture)
    STREAM,
    auth,
    doctor,
    new_room,
    patient_ws,
    serve,
    tls,
    until,
)
from vrmi.streaming import limits, wire
from vrmi.streaming.blobs import Blob
from vrmi.streaming.outbox import Viewer
from vrmi.streaming.quic_config import configuration
from vrmi.streaming.rooms import Room

# Within the control limit: a JSON decoder recurses at each bracket before it finds them unclosed.
NESTED = b'{"kind":"ping","t":' + b"[" * 8000
NESTED_HELLO = b'{"kind":"hello","stream":' + b'{"a":' * 2500
NOT_FINITE = b'{"kind":"ping","t":NaN}'
HOSTILE = [bytes([1, 3]) + b for b in (NESTED, NESTED_HELLO, NOT_FINITE, b'{"kind":"ping","t":-Infinity}')]


def hello(**stream) -> bytes:
    return wire.encode_control({"kind": "hello", "stream": {**STREAM, **stream}})


# --- 1. JSON no decoder survives: deep nesting, NaN -----------------------------------------


def test_deep_json_and_non_finite_numbers_are_refused_by_every_room_handler():
    room = Room("r")
    for data in HOSTILE:
        assert room.on_patient_message(data) == []
        assert room.on_doctor_message(data) == []
    assert room.stats["rejected:control"] == 2 * len(HOSTILE)
    assert room.stream is None


def test_deep_json_on_the_sockets_and_the_redeem_route(tls):  # noqa: F811
    """WSS patient and doctor get on (a ping still answers after it); /api/redeem answers 400 with
    one line, not a 500 with a traceback."""
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        pat = await patient_ws(server, http, pin, room["patient_token"])
        doc = await doctor(server, http, pin, room["doctor_token"])
        await until(doc, lambda k, v: k == "state")
        for data in HOSTILE:
            await pat.send_bytes(data)
            await doc.send_bytes(data)
        ping = wire.encode_control({"kind": "ping", "t": 1})
        await pat.send_bytes(ping)
        assert wire.decode_control((await pat.receive()).data)["kind"] == "pong"
        await doc.send_bytes(ping)
        assert (await until(doc, lambda k, v: k == "pong"))["t"] == 1
        for payload in (NESTED, b'{"code":' + b"[" * 20_000 + b"]" * 20_000 + b"}", b'{"code": NaN}'):
            r = await http.post(f"{server.base_url}/api/redeem", ssl=pin, data=payload,
                                headers={"Content-Type": "application/json"})
            text = await r.text()
            assert r.status == 400 and len(text.splitlines()) == 1, (r.status, text)
            assert "Traceback" not in text
        info = await (await http.get(f"{server.base_url}/api/room", ssl=pin,
                                     headers=auth(room["doctor_token"]))).json()
        assert info["stats"]["rejected:control"] == 2 * len(HOSTILE)


async def quic_first_message(server, data: bytes, timeout: float = 5.0,
                             then: bytes = b"") -> tuple[list[dict], int | None]:
    """A raw QUIC client that sends data as its first stream message (and the stream bytes then
    after it) -> (the relay's replies, the error code it closed the connection with)."""
    config = configuration(is_client=True)
    config.verify_mode = ssl.CERT_NONE
    replies: list[dict] = []
    closed: asyncio.Future[int] = asyncio.get_running_loop().create_future()
    decoder = wire.StreamDecoder()
    async with connect("127.0.0.1", server.port, configuration=config) as protocol:
        handler = protocol.quic_event_received

        def on_event(ev):
            if isinstance(ev, StreamDataReceived):
                replies.extend(wire.decode_control(m) for m in decoder.feed(ev.data))
            elif isinstance(ev, ConnectionTerminated) and not closed.done():
                closed.set_result(ev.error_code)
            handler(ev)

        protocol.quic_event_received = on_event
        stream = protocol._quic.get_next_available_stream_id()
        protocol._quic.send_stream_data(stream, wire.frame_stream(data) + then)
        protocol.transmit()
        try:
            code: int | None = await asyncio.wait_for(asyncio.shield(closed), timeout)
        except TimeoutError:
            code = None
    return replies, code


def test_deep_json_as_the_quic_login_is_refused_with_401(tls):  # noqa: F811
    @serve(tls, quic=True)
    async def body(server, http, pin):
        for data in HOSTILE:
            replies, code = await quic_first_message(server, data)
            assert replies == [{"kind": "error", "status": 401}] and code == 0x1000 + 401
        assert (await http.get(f"{server.base_url}/api/health", ssl=pin)).status == 200


# --- 2. The hello: the state built from it always fits --------------------------------------


def test_the_largest_hello_accepted_still_makes_a_state_that_fits():
    """The worst case the checks allow (every joint name and the model's name at their longest,
    all five blobs stored): the state message is encodable, so doctors can always join."""
    names: list[str] = []
    stream = {**STREAM, "hand_model": "\u00e9" * limits.MAX_NAME, "fps": limits.MAX_FPS,
              "moving": [0], "joint_names": names}

    def size():
        return len(json.dumps(stream, separators=(",", ":")))

    # Escaped, each é is 6 bytes: as many whole names as fit, the last cut to just under the limit.
    while len(names) < limits.MAX_JOINTS and size() <= limits.MAX_STREAM_JSON:
        names.append("\u00e9" * limits.MAX_NAME)
    while size() > limits.MAX_STREAM_JSON:
        names[-1] = names[-1][:-1]
    room = Room("r")
    room.on_patient_message(hello(**stream))
    assert room.stream == stream and room.stats["rejected"] == 0
    for name in wire.BLOB_KINDS:  # len() of a range is all a state message reads of a blob
        room.blobs[name] = Blob("f" * 64, range(wire.MAX_BLOB))  # type: ignore[arg-type]
    assert len(room.state_message()) <= limits.MAX_CONTROL
    names[-1] += "\u00e9"
    assert room.on_patient_message(hello(**stream)) == [] and room.stats["rejected:control"] == 1


@pytest.mark.parametrize("stream", [
    {"joint_names": [f"j{i}" for i in range(limits.MAX_JOINTS + 1)], "moving": [0]},
    {"joint_names": ["x" * (limits.MAX_NAME + 1)] + STREAM["joint_names"][1:]},
    {"joint_names": STREAM["joint_names"][:20] + [3]},
    {"moving": [True] + STREAM["moving"][1:]},
    {"moving": [0, 0]},
    {"fps": "30"}, {"fps": 0}, {"fps": -1.0}, {"fps": limits.MAX_FPS * 2}, {"fps": True},
    {"hand_model": 7}, {"hand_model": ""}, {"hand_model": "m" * (limits.MAX_NAME + 1)},
    {"side": ["right"]},
    {"joint_names": ["\u00e9" * limits.MAX_NAME] * 40, "moving": [0]},  # over 12 KiB escaped
])
def test_a_hello_out_of_bounds_is_refused_and_the_stream_kept(stream):
    room = Room("r")
    room.on_patient_message(hello())
    assert room.on_patient_message(hello(**stream)) == []
    assert room.stats["rejected:control"] == 1 and room.stream == STREAM
    room.join()  # the state still encodes


def test_a_16_kib_hello_does_not_brick_the_room(tls):  # noqa: F811
    """About 16 KiB of joint names: refused; a doctor joins, and the patient can reconnect."""
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        names = [f"joint-{i:03d}-" + "n" * 50 for i in range(255)]
        names[-1] += "n" * (limits.MAX_CONTROL - len(hello(joint_names=names, moving=[0])))
        big = hello(joint_names=names, moving=[0])
        assert len(big) == limits.MAX_CONTROL  # as large as a control message may be
        pat = await patient_ws(server, http, pin, room["patient_token"])
        await pat.send_bytes(big)
        await pat.send_bytes(wire.encode_control({"kind": "ping", "t": 1}))
        assert wire.decode_control((await pat.receive()).data)["kind"] == "pong"
        doc = await doctor(server, http, pin, room["doctor_token"])
        assert (await until(doc, lambda k, v: k == "state"))["stream"] is None
        await pat.close()
        again = await patient_ws(server, http, pin, room["patient_token"])
        await again.send_bytes(hello())
        assert (await until(doc, lambda k, v: k == "state" and v["stream"]))["stream"] == STREAM


# --- 4. A doctor too slow for its control messages ------------------------------------------


async def raw_doctor(port: int, token: str, rcvbuf: int = 4096):
    """A doctor's WebSocket on a socket with a tiny receive buffer, read only when the test
    says: a slow reader the relay cannot push past. -> (reader, writer)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    reader, writer = await asyncio.open_connection(sock=sock, ssl=ctx, server_hostname="127.0.0.1",
                                                   limit=rcvbuf)
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write(("GET /ws/doctor HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  f"Sec-WebSocket-Protocol: vrmi.1, bearer.{token}\r\n\r\n").encode())
    head = await reader.readuntil(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 101"), head
    return reader, writer


async def read_frame(reader) -> tuple[int, bytes]:
    """One unmasked server frame -> (opcode, payload)."""
    b0, b1 = await reader.readexactly(2)
    n = b1 & 0x7F
    if n == 126:
        (n,) = struct.unpack(">H", await reader.readexactly(2))
    elif n == 127:
        (n,) = struct.unpack(">Q", await reader.readexactly(8))
    return b0 & 0x0F, await reader.readexactly(n)


async def upload_models(pat, n: int) -> list[str]:
    """n small model blobs, one after another (each stored is a blob notice) -> their SHA-256."""
    digests = []
    for i in range(n):
        data = f"model {i}".encode()
        digests.append(hashlib.sha256(data).hexdigest())
        await pat.send_bytes(wire.encode_control({"kind": "offer", "blob": "model", "size": len(data),
                                                  "sha256": digests[-1]}))
        await pat.send_bytes(wire.split_blob("model", data)[0])
    return digests


def test_a_doctor_too_slow_for_its_notices_is_closed_not_silently_skipped(tls):  # noqa: F811
    """A doctor that does not read while ~7 MB of state changes (past the ~4 MB a socket's send
    buffer grows to here) and then 300 blob notices come: it gets an unbroken run of the
    notices, then a close with CLOSE_TOO_SLOW, never a gap; reconnected, it has the whole state."""
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        reader, writer = await raw_doctor(server.port, room["doctor_token"])
        pat = await patient_ws(server, http, pin, room["patient_token"])
        names = [f"{i:02d}" + "\u00e9" * 62 for i in range(30)]  # 6 bytes a character, escaped
        for i in range(600):
            await pat.send_bytes(hello(hand_model=f"h{i}", joint_names=names))
        digests = await upload_models(pat, 300)
        while (reply := wire.decode_control((await pat.receive()).data)).get("sha256") != digests[-1] \
                or reply["kind"] != "stored":
            pass  # the relay has taken every upload before the doctor reads again
        seen, close = [], None
        while close is None:
            opcode, payload = await asyncio.wait_for(read_frame(reader), 20)
            if opcode == 8:
                close = struct.unpack(">H", payload[:2])[0]
            elif opcode == 2 and (msg := wire.decode_control(payload))["kind"] == "blob":
                seen.append(digests.index(msg["sha256"]))
        writer.close()
        assert close == limits.CLOSE_TOO_SLOW
        assert seen == list(range(len(seen))) and len(seen) < 300
        again = await doctor(server, http, pin, room["doctor_token"])
        state = await until(again, lambda k, v: k == "state")
        assert state["blobs"]["model"]["sha256"] == digests[-1] and state["stream"]["hand_model"] == "h599"


def test_a_doctor_that_keeps_up_gets_every_notice(tls):  # noqa: F811
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        doc = await doctor(server, http, pin, room["doctor_token"])
        pat = await patient_ws(server, http, pin, room["patient_token"])
        seen: list[str] = []
        reading = asyncio.create_task(until(doc, lambda k, v: k == "blob" and (seen.append(v["sha256"])
                                                                        or len(seen) == 300), timeout=30))
        digests = await upload_models(pat, 300)
        await reading
        assert seen == digests


def test_a_state_replaces_the_states_and_blob_notices_still_queued():
    """What a doctor's outbox keeps when it cannot send: the newest state holds every earlier
    state and blob notice; a pong or a closing notice is kept in its place."""
    async def main():
        v = Viewer(control_limit=4)
        v.push_state(b"s1")
        v.push_control(b"blob", in_state=True)
        v.push_control(b"pong")
        v.push_state(b"s2")
        assert [await v.next(), await v.next()] == [b"pong", b"s2"] and not v.pending
        for m in (b"a", b"b", b"c", b"d"):
            v.push_control(m)
        v.push_control(b"e")
        assert v.behind.is_set() and not v.pending
    asyncio.run(main())


# --- 5. The wrong-code throttle behind a reverse proxy ----------------------------------------


async def wrong_codes(server, http, pin, n, forwarded=None):
    statuses = []
    for _ in range(n):
        r = await http.post(f"{server.base_url}/api/redeem", ssl=pin, json={"code": "AAAA-AAAA"},
                            headers=forwarded or {})
        statuses.append(r.status)
    return statuses


def test_behind_a_trusted_proxy_the_throttle_keys_on_the_forwarded_address(tls):  # noqa: F811
    @serve(tls, server_kw={"trusted_proxies": ["127.0.0.1"]})
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        one = {"X-Forwarded-For": "203.0.113.9"}
        assert await wrong_codes(server, http, pin, 22, one) == [401] * 20 + [429] * 2
        # Another client behind the same proxy is not locked out (RFC 7239's header too).
        r = await http.post(f"{server.base_url}/api/redeem", ssl=pin, json={"code": room["code"]},
                            headers={"Forwarded": 'for="[2001:db8::7]:4711";proto=https'})
        assert r.status == 200
        # A client that forges the header in front of the proxy does not escape: the proxy
        # appends the address it saw, and that is the one counted.
        forged = {"X-Forwarded-For": "198.51.100.1, 203.0.113.9"}
        assert await wrong_codes(server, http, pin, 1, forged) == [429]


def test_without_a_trusted_proxy_forwarded_headers_are_ignored(tls):  # noqa: F811
    @serve(tls)
    async def body(server, http, pin):
        statuses = []
        for i in range(21):
            statuses += await wrong_codes(server, http, pin, 1, {"X-Forwarded-For": f"192.0.2.{i}"})
        assert statuses == [401] * 20 + [429]


def test_serve_takes_trusted_proxies():
    import argparse

    from vrmi.cli import relay as relay_command

    parser = argparse.ArgumentParser()
    relay_command.add_parser(parser.add_subparsers())
    args = parser.parse_args(["relay", "--trusted-proxy", "10.0.0.1", "--trusted-proxy", "fd00::/8"])
    assert args.trusted_proxy == ["10.0.0.1", "fd00::/8"]



# --- 3. Connection caps, deadlines and rates ----------------------------------------------------


def tls_client() -> ssl.SSLContext:
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    return ctx


async def tls_connection(port: int, source: str = "127.0.0.1"):
    """An idle TLS connection from a loopback source address -> (reader, writer)."""
    return await asyncio.open_connection("127.0.0.1", port, ssl=tls_client(), local_addr=(source, 0))


async def health_from(server, source: str) -> int:
    connector = aiohttp.TCPConnector(local_addr=(source, 0), ssl=tls_client())
    async with aiohttp.ClientSession(connector=connector) as http:
        async with http.get(f"{server.base_url}/api/health") as r:
            return r.status


async def refusal(connection) -> tuple[int, str]:
    """What the relay answers a connection it does not take -> (status, its one-line body).
    connection: (reader, writer), the writer kept (dropped, it would close the socket first)."""
    head, _, body = (await asyncio.wait_for(connection[0].read(), 5)).partition(b"\r\n\r\n")
    return int(head.split()[1]), body.decode()


def test_connections_are_capped_per_address_and_in_all(tls):  # noqa: F811
    """The default per-address cap: the 65th idle connection from one address is answered 429,
    while another address is served; one closed lets the next in."""
    @serve(tls)
    async def body(server, http, pin):
        per = limits.Limits().max_connections_per_address
        held = [await tls_connection(server.port) for _ in range(per)]
        status, text = await refusal(await tls_connection(server.port))
        assert status == 429 and text == '{"error": "too many connections from this address"}\n'
        assert await health_from(server, "127.0.0.2") == 200
        held.pop()[1].close()
        await asyncio.sleep(0.2)
        reader, writer = await tls_connection(server.port)
        writer.write(b"GET /api/health HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        assert (await asyncio.wait_for(reader.read(), 5)).startswith(b"HTTP/1.1 200")
        for _, w in held:
            w.close()


def test_the_relay_refuses_past_its_connection_cap(tls):  # noqa: F811
    @serve(tls, server_kw={"limits": limits.Limits(max_connections=4)})
    async def body(server, http, pin):
        held = [await tls_connection(server.port, f"127.0.0.{2 + i}") for i in range(4)]
        status, text = await refusal(await tls_connection(server.port, "127.0.0.9"))
        assert status == 503 and "as many connections as it takes" in text
        assert server.gate.held == 4 and server.gate.refused == 1
        for _, w in held:
            w.close()
        await asyncio.sleep(0.2)
        assert server.gate.held == 0 and await health_from(server, "127.0.0.9") == 200


def test_slow_handshakes_heads_and_bodies_are_cut_off(tls):  # noqa: F811
    """A TCP connection that never starts TLS, a request head sent a byte at a time, a body that
    does not come: each ends at its deadline, and the relay serves others meanwhile."""
    quick = limits.Limits(handshake_timeout_s=0.5, header_timeout_s=0.5, body_timeout_s=0.5)

    @serve(tls, server_kw={"limits": quick})
    async def body(server, http, pin):
        loop = asyncio.get_running_loop()
        raw, _ = await asyncio.open_connection("127.0.0.1", server.port)
        assert await asyncio.wait_for(raw.read(), 3) == b""
        reader, writer = await tls_connection(server.port)
        start = loop.time()
        for byte in b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"x" * 30:
            if writer.is_closing() or reader.at_eof():
                break
            writer.write(bytes([byte]))
            await asyncio.sleep(0.05)
        assert await asyncio.wait_for(reader.read(), 3) == b"" and loop.time() - start < 2
        reader, writer = await tls_connection(server.port)
        writer.write(b"POST /api/redeem HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 100\r\n\r\n{\"code\": ")
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 3)
        length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
        assert head.startswith(b"HTTP/1.1 408")
        assert await reader.readexactly(length) == b'{"error": "the request body came too slowly"}'
        assert (await http.get(f"{server.base_url}/api/health", ssl=pin)).status == 200


def test_requests_on_one_connection_are_rate_limited(tls):  # noqa: F811
    @serve(tls, server_kw={"limits": limits.Limits(http_requests_per_s=1, http_burst=5)})
    async def body(server, http, pin):
        connector = aiohttp.TCPConnector(limit=1, ssl=pin)
        async with aiohttp.ClientSession(connector=connector) as one:
            statuses = [(await one.get(f"{server.base_url}/api/health")).status for _ in range(6)]
        assert statuses == [200] * 5 + [429]
        assert (await http.get(f"{server.base_url}/api/health", ssl=pin)).status == 200


def test_a_flooding_patient_is_slowed_to_its_rate_and_others_are_served(tls):  # noqa: F811
    """2000 messages at once from a patient allowed 100 a second: it is read at that rate (TCP
    holds the rest back), its connection stays up, and another room's patient is answered."""
    @serve(tls, server_kw={"limits": limits.Limits(patient_messages_per_s=100, patient_burst=100)})
    async def body(server, http, pin):
        flooded, other = await new_room(server, http, pin), await new_room(server, http, pin)
        room = server.registry.rooms[flooded["room"]]
        pat = await patient_ws(server, http, pin, flooded["patient_token"])
        flood = asyncio.gather(*(pat.send_bytes(bytes([1, 9])) for _ in range(2000)))
        await asyncio.sleep(1.0)
        assert 100 <= room.stats["rejected"] <= 100 + 100 * 1.0 + 50
        calm = await patient_ws(server, http, pin, other["patient_token"])
        start = asyncio.get_running_loop().time()
        await calm.send_bytes(wire.encode_control({"kind": "ping", "t": 1}))
        assert wire.decode_control((await calm.receive()).data)["kind"] == "pong"
        assert asyncio.get_running_loop().time() - start < 0.5
        flood.cancel()
        assert not pat.closed


def test_quic_validates_addresses_with_a_retry(tls):  # noqa: F811
    """A client's first Initial, from an address not yet validated, is answered with a Retry:
    the relay holds nothing for a spoofed source."""
    import time

    from aioquic.buffer import Buffer
    from aioquic.quic.connection import QuicConnection
    from aioquic.quic.packet import QuicPacketType, pull_quic_header

    @serve(tls, quic=True)
    async def body(server, http, pin):
        client = QuicConnection(configuration=configuration(is_client=True))
        client.connect(("127.0.0.1", server.port), now=time.time())
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        for data, _ in client.datagrams_to_send(now=time.time()):
            await loop.sock_sendto(sock, data, ("127.0.0.1", server.port))
        reply = await asyncio.wait_for(loop.sock_recv(sock, 2048), 3)
        sock.close()
        assert pull_quic_header(Buffer(data=reply), host_cid_length=8).packet_type == QuicPacketType.RETRY


async def quic_closed_with(server, timeout: float = 5.0) -> tuple[int, str] | None:
    """A QUIC client that sends nothing after its handshake -> the error code and reason the
    relay closes it with (None if it does not within timeout)."""
    config = configuration(is_client=True)
    config.verify_mode = ssl.CERT_NONE
    closed: asyncio.Future[tuple[int, str]] = asyncio.get_running_loop().create_future()
    async with connect("127.0.0.1", server.port, configuration=config, wait_connected=False) as protocol:
        handler = protocol.quic_event_received

        def on_event(ev):
            if isinstance(ev, ConnectionTerminated) and not closed.done():
                closed.set_result((ev.error_code, ev.reason_phrase))
            handler(ev)

        protocol.quic_event_received = on_event
        protocol.transmit()  # its Initial: connect() sends nothing without wait_connected
        try:
            return await asyncio.wait_for(asyncio.shield(closed), timeout)
        except TimeoutError:
            return None


def test_quic_connections_are_capped_and_must_authenticate_in_time(tls):  # noqa: F811
    quick = limits.Limits(quic_max_connections=1, auth_timeout_s=1.0)

    @serve(tls, quic=True, server_kw={"limits": quick})
    async def body(server, http, pin):
        start = asyncio.get_running_loop().time()
        first = asyncio.create_task(quic_closed_with(server))
        await asyncio.sleep(0.3)
        full = "the relay has as many connections as it takes; try again later"
        assert await quic_closed_with(server) == (QuicErrorCode.CONNECTION_REFUSED, full)
        assert await first == (0x1000 + 408, "authenticate first")
        assert asyncio.get_running_loop().time() - start < 3
        replies, code = await quic_first_message(server, wire.encode_control({"kind": "auth", "token": "x"}))
        assert replies == [{"kind": "error", "status": 401}]  # the slot was given back


def test_a_quic_patient_past_its_message_rate_is_closed(tls):  # noqa: F811
    """Over QUIC a stream message cannot be held back or dropped: past the rate the patient is
    closed with 0x1000 + 429; the relay goes on serving."""
    @serve(tls, quic=True, server_kw={"limits": limits.Limits(patient_messages_per_s=5, patient_burst=10)})
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        pings = b"".join(wire.frame_stream(wire.encode_control({"kind": "ping", "t": i})) for i in range(30))
        replies, code = await quic_first_message(
            server, wire.encode_control({"kind": "auth", "token": room["patient_token"]}), then=pings)
        assert replies[0] == {"kind": "welcome"} and code == 0x1000 + 429
        assert 1 <= sum(r["kind"] == "pong" for r in replies) <= 10
        assert (await http.get(f"{server.base_url}/api/health", ssl=pin)).status == 200


def test_a_request_body_past_its_limit_and_an_expired_code_are_refused(tls):  # noqa: F811
    @serve(tls, code_ttl_s=0.2)
    async def body(server, http, pin):
        r = await http.post(f"{server.base_url}/api/redeem", ssl=pin,
                            data=b'{"code": "' + b"A" * limits.MAX_REQUEST_BODY + b'"}')
        assert r.status == 413
        room = await new_room(server, http, pin)
        await asyncio.sleep(0.3)
        r = await http.post(f"{server.base_url}/api/redeem", ssl=pin, json={"code": room["code"]})
        assert r.status == 401 and await r.json() == {"error": "no valid code"}
