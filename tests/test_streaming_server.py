"""The relay on real sockets (127.0.0.1, TLS): tokens, relaying, bad input, resume."""

from __future__ import annotations

import asyncio
import hashlib
import io
import ssl
import time

import aiohttp
import numpy as np
import pytest
from aioquic.asyncio import connect

from vrmi.streaming import wire
from vrmi.streaming.adapters import peer_certificate_der
from vrmi.streaming.errors import AuthError, BlobRefused, Refused
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.log import setup_logging
from vrmi.streaming.outbox import Viewer
from vrmi.streaming.publisher import Publisher
from vrmi.streaming.quic_config import configuration
from vrmi.streaming.quic_link import QuicLink
from vrmi.streaming.quic_relay import QuicRelay
from vrmi.streaming.registry import Registry
from vrmi.streaming.rooms import PATIENT, Room
from vrmi.streaming.server import RelayServer
from vrmi.streaming.tls import ensure_self_signed

STREAM = {"hand_model": "anny", "side": "right", "joint_names": [f"j{i}" for i in range(21)],
          "moving": list(range(16)), "fps": 30.0}
LOG = io.StringIO()


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    return ensure_self_signed(tmp_path_factory.mktemp("tls"))


def serve(tls, registry_type=Registry, quic=False, server_kw=None, **kw):
    """Run an async test body against a fresh server (and its QUIC side when quic):
    body(server, http, pin). server_kw: RelayServer's own arguments (limits, trusted proxies)."""
    def wrap(body):
        async def main():
            setup_logging(LOG)
            server = RelayServer(*tls, port=0, registry=registry_type(**kw), **(server_kw or {}))
            await server.start()
            relay = QuicRelay(server) if quic else None
            pin = aiohttp.Fingerprint(bytes.fromhex(server.fingerprint))
            try:
                if relay is not None:
                    await relay.start()
                async with aiohttp.ClientSession() as http:
                    await asyncio.wait_for(body(server, http, pin), 30)
            finally:
                if relay is not None:
                    relay.stop()
                await server.stop()
        asyncio.run(main())
    return wrap


async def new_room(server, http, pin) -> dict:
    r = await http.post(f"{server.base_url}/api/rooms", ssl=pin,
                        headers={"Authorization": f"Bearer {server.doctor_key}"})
    assert r.status == 201
    return await r.json()


def auth(token):
    return {"Authorization": f"Bearer {token}"}


async def doctor(server, http, pin, token):
    return await http.ws_connect(f"wss://127.0.0.1:{server.port}/ws/doctor", ssl=pin,
                                 protocols=("vrmi.1", f"bearer.{token}"))


async def until(ws, pred, timeout=5.0):
    """Read the doctor's socket until pred(kind, value) holds; returns that value."""
    end = time.monotonic() + timeout
    while True:
        msg = await asyncio.wait_for(ws.receive(), max(0.01, end - time.monotonic()))
        assert msg.type == aiohttp.WSMsgType.BINARY, msg
        if wire.message_type(msg.data) == wire.POSE:
            value, kind = wire.decode_pose(msg.data), "pose"
        else:
            value = wire.decode_control(msg.data)
            kind = value["kind"]
        if pred(kind, value):
            return value


def pose(seq, publisher=None, x=0.0):
    q = np.tile([0.0, 0.0, 0.0, 1.0], (16, 1))
    t = publisher.clock_us() if publisher else time.time_ns() // 1000
    return wire.WirePose(seq, t, True, 0.9, np.array([x, 0.0, 0.4]), q)


def start_publisher(room, transport="wss"):
    inv = parse_invitation(room["invite"])
    pub = Publisher(inv, tls_for(inv), transport)
    pub.set_stream(STREAM)
    return pub, asyncio.create_task(pub.run())


def test_tokens_scopes_expiry_and_revocation(tls):
    @serve(tls)
    async def body(server, http, pin):
        base = server.base_url
        assert (await http.post(f"{base}/api/rooms", ssl=pin)).status == 401
        assert (await http.post(f"{base}/api/rooms", ssl=pin, headers=auth("x" * 43))).status == 401
        room = await new_room(server, http, pin)
        assert (await http.get(f"{base}/api/room", ssl=pin)).status == 401
        assert (await http.get(f"{base}/api/room", ssl=pin, headers=auth("nope"))).status == 401
        r = await http.get(f"{base}/api/room", ssl=pin, headers=auth(room["patient_token"]))
        assert r.status == 403 and "room" not in await r.json()
        assert (await http.get(f"{base}/api/room/blob/model", ssl=pin,
                               headers=auth(room["patient_token"]))).status == 403
        assert (await http.get(f"{base}/api/room", ssl=pin, headers=auth(room["doctor_token"]))).status == 200
        # Scopes on the sockets: a doctor cannot publish, a patient cannot watch.
        for path, token in (("patient", room["doctor_token"]), ("doctor", room["patient_token"]),
                            ("doctor", None)):
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                await http.ws_connect(f"wss://127.0.0.1:{server.port}/ws/{path}", ssl=pin,
                                      protocols=("vrmi.1",) + ((f"bearer.{token}",) if token else ()))
            assert e.value.status == (403 if token else 401)
        # The short code: single use, then refused.
        inv = parse_invitation(room["code"], server=f"{base}#fp={server.fingerprint}")
        got = await redeem(inv, tls_for(inv))
        assert got.token and got.token != room["patient_token"]
        r = await http.post(f"{base}/api/redeem", ssl=pin, json={"code": room["code"]})
        assert r.status == 401
        # Re-inviting revokes the old patient token (403), and the new one works.
        r = await http.post(f"{base}/api/room/invite", ssl=pin, headers=auth(room["doctor_token"]))
        fresh = await r.json()
        with pytest.raises(aiohttp.WSServerHandshakeError) as e:
            await http.ws_connect(f"wss://127.0.0.1:{server.port}/ws/patient", ssl=pin,
                                  headers=auth(room["patient_token"]))
        assert e.value.status == 403
        ws = await http.ws_connect(f"wss://127.0.0.1:{server.port}/ws/patient", ssl=pin,
                                   headers=auth(fresh["patient_token"]))
        await ws.close()
        # Closing the room revokes the doctor too.
        assert (await http.delete(f"{base}/api/room",
                                  ssl=pin, headers=auth(room["doctor_token"]))).status == 200
        assert (await http.get(f"{base}/api/room", ssl=pin, headers=auth(room["doctor_token"]))).status == 403


def test_tokens_expire(tls):
    @serve(tls, token_ttl_s=0.2)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        assert (await http.get(f"{server.base_url}/api/room",
                               ssl=pin, headers=auth(room["doctor_token"]))).status == 200
        await asyncio.sleep(0.3)
        r = await http.get(f"{server.base_url}/api/room", ssl=pin, headers=auth(room["doctor_token"]))
        assert r.status == 401 and (await r.json())["error"] == "token expired"


def test_wrong_codes_are_throttled():
    reg = Registry()
    reg.create_room()
    statuses = []
    for _ in range(25):
        try:
            reg.redeem("AAAA-AAAA")
        except AuthError as e:
            statuses.append(e.status)
    assert statuses[:20] == [401] * 20 and set(statuses[20:]) == {429}


def test_live_relay_late_joiner_and_patient_disconnect(tls):
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        pub, task = start_publisher(room)
        await asyncio.wait_for(pub.connected.wait(), 5)
        await asyncio.sleep(0.3)  # a few pings: the clock offset
        done = pub.publish_blob("texture", b"\x89PNG" + bytes(200_000))
        for i in range(10):
            pub.publish_pose(pose(i, pub, x=i / 100))
            await asyncio.sleep(0.02)
        await asyncio.wait_for(done, 5)
        # A doctor joining now sees the stream, the blobs and the newest pose at once.
        ws = await doctor(server, http, pin, room["doctor_token"])
        state = await until(ws, lambda k, v: k == "state")
        assert state["patient"] == "live" and state["stream"]["moving"] == STREAM["moving"]
        assert state["blobs"]["texture"]["size"] == 200_004
        latest = await until(ws, lambda k, v: k == "pose")
        assert latest.seq == 9
        lat = []
        for i in range(10, 40):
            pub.publish_pose(pose(i, pub))
            p = await until(ws, lambda k, v: k == "pose")
            lat.append(time.time_ns() // 1000 - p.capture_us)
            await asyncio.sleep(0.01)
        assert np.median(lat) < 50_000  # loopback, microseconds
        r = await http.get(f"{server.base_url}/api/room/blob/texture",
                           ssl=pin, headers=auth(room["doctor_token"]))
        assert hashlib.sha256(await r.read()).hexdigest() == state["blobs"]["texture"]["sha256"]
        # The patient drops out: the doctor is told, then told again when it is back.
        pub.stop()
        await task
        assert (await until(ws, lambda k, v: k == "state"))["patient"] == "offline"
        pub2, task2 = start_publisher(room)
        assert (await until(ws, lambda k, v: k == "state" and v["patient"] == "live"))
        pub2.publish_pose(pose(0, pub2))  # a restarted sequence is accepted
        assert (await until(ws, lambda k, v: k == "pose")).seq == 0
        pub2.stop()
        await task2
        await ws.close()


def test_malformed_frames_are_counted_and_the_connection_survives(tls):
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        url = f"wss://127.0.0.1:{server.port}/ws/patient"
        ws = await http.ws_connect(url, ssl=pin, headers=auth(room["patient_token"]))
        good = wire.encode_pose(pose(1))
        await ws.send_bytes(good)  # before the hello: refused
        await ws.send_bytes(wire.encode_control({"kind": "hello", "stream": STREAM}))
        bad = [good[:30], good + b"x", bytes([2]) + good[1:], bytes([1, 77, 0]), b"",
               wire.encode_pose(wire.WirePose(2, 0, True, 1, np.zeros(3), np.tile([0, 0, 0, 1.0], (3, 1)))),
               bytes([1, 3]) + b"{]", wire.encode_control({"kind": "offer", "blob": "texture", "size": -1}),
               wire.split_blob("model", b"never offered")[0]]
        for b in bad:
            await ws.send_bytes(b)
        await ws.send_str("text is not the protocol")
        # The offered texture with one chunk tampered: discarded, and asked for again.
        blob = bytes(range(256)) * 1000
        await ws.send_bytes(wire.encode_control({"kind": "offer", "blob": "texture", "size": len(blob),
                                                 "sha256": hashlib.sha256(blob).hexdigest()}))
        need = wire.decode_control((await ws.receive()).data)
        assert need["missing"] == list(range(wire.chunk_count(len(blob))))
        chunks = wire.split_blob("texture", blob)
        tampered = bytearray(chunks[1])
        tampered[100] ^= 0xFF
        await ws.send_bytes(chunks[0])
        await ws.send_bytes(bytes(tampered))
        await ws.send_bytes(wire.encode_control({"kind": "offer", "blob": "texture", "size": len(blob),
                                                 "sha256": hashlib.sha256(blob).hexdigest()}))
        assert wire.decode_control((await ws.receive()).data)["missing"] == list(range(1, len(chunks)))
        await ws.send_bytes(good)  # still connected, still relaying
        await asyncio.sleep(0.2)
        r = await http.get(f"{server.base_url}/api/room", ssl=pin, headers=auth(room["doctor_token"]))
        info = await r.json()
        assert info["stats"]["poses_in"] == 1
        assert info["stats"]["rejected"] == len(bad) + 3  # + the early pose, the text, the chunk
        assert info["stats"]["rejected:chunk"] == 2 and "texture" not in info["blobs"]
        # Oversized: the socket is closed cleanly (1009), the server carries on.
        await ws.send_bytes(bytes([1, 2]) + bytes(wire.MAX_MESSAGE))
        msg = await ws.receive()
        assert msg.type == aiohttp.WSMsgType.CLOSE and msg.data == 1009
        r = await http.get(f"{server.base_url}/api/health", ssl=pin)
        assert (await r.json())["ok"]
        ws2 = await http.ws_connect(url, ssl=pin, headers=auth(room["patient_token"]))
        await ws2.close()


def test_rooms_do_not_mix(tls):
    @serve(tls)
    async def body(server, http, pin):
        rooms = [await new_room(server, http, pin) for _ in range(5)]
        pubs = [start_publisher(r) for r in rooms]
        docs = [await doctor(server, http, pin, r["doctor_token"]) for r in rooms]
        for p, _ in pubs:
            await asyncio.wait_for(p.connected.wait(), 5)
        for k, (p, _) in enumerate(pubs):
            p.publish_pose(pose(1, p, x=k / 10))
        for k, ws in enumerate(docs):
            got = await until(ws, lambda kind, v: kind == "pose")
            assert got.translation[0] == pytest.approx(k / 10, abs=1e-3)
        for p, t in pubs:
            p.stop()
            await t


def test_upload_resumes_after_a_broken_connection(tls):
    """Blob transfer through a proxy that cuts the first connection mid-texture."""
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        cut = {"left": 150_000, "connections": 0}

        async def pipe(reader, writer, limit):
            try:
                while data := await reader.read(16384):
                    if limit is not None:
                        cut["left"] -= len(data)
                        if cut["left"] < 0:
                            break
                    writer.write(data)
                    await writer.drain()
            finally:
                writer.close()

        async def handle(reader, writer):
            cut["connections"] += 1
            up_r, up_w = await asyncio.open_connection("127.0.0.1", server.port)
            first = cut["connections"] == 1
            await asyncio.gather(pipe(reader, up_w, 0 if first else None), pipe(up_r, writer, None),
                                 return_exceptions=True)

        proxy = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = proxy.sockets[0].getsockname()[1]
        inv = parse_invitation(room["invite"].replace(f":{server.port}/", f":{port}/"))
        pub = Publisher(inv, tls_for(inv))
        pub.set_stream(STREAM)
        blob = np.random.default_rng(0).bytes(600_000)
        done = pub.publish_blob("recording", blob)
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(done, 20)
        pub.stop()
        await task
        proxy.close()
        assert pub.stats["connections"] >= 2
        # Resumed, not restarted: fewer chunks than two whole sends.
        assert pub.stats["chunks_sent"] < 2 * wire.chunk_count(len(blob))
        r = await http.get(f"{server.base_url}/api/room/blob/recording",
                           ssl=pin, headers=auth(room["doctor_token"]))
        assert await r.read() == blob


def test_viewer_is_latest_frame_wins():
    async def main():
        v = Viewer()
        for i in range(10):
            v.push_pose(bytes([i]))
        v.push_control(b"c")
        assert await v.next() == b"c"  # control messages first, in order
        assert await v.next() == bytes([9])
        assert v.replaced == 9
    asyncio.run(main())


def test_room_resume_offer_and_stale_datagrams():
    room = Room("r")
    room.on_patient_message(wire.encode_control({"kind": "hello", "stream": STREAM}))
    blob = bytes(3 * wire.CHUNK_SIZE)
    offer = wire.encode_control({"kind": "offer", "blob": "model", "size": len(blob),
                                 "sha256": hashlib.sha256(blob).hexdigest()})
    chunks = wire.split_blob("model", blob)
    room.on_patient_message(offer)
    room.on_patient_message(chunks[0])
    room.on_patient_message(chunks[2])
    assert wire.decode_control(room.on_patient_message(offer)[0])["missing"] == [1]
    assert wire.decode_control(room.on_patient_message(chunks[1])[0])["kind"] == "stored"
    assert wire.decode_control(room.on_patient_message(offer)[0])["missing"] == []
    for seq in (5, 3, 6):  # 3 arrived late: stale, dropped
        room.on_patient_message(wire.encode_pose(pose(seq)))
    assert room.stats["poses_in"] == 2 and room.stats["poses_stale"] == 1
    assert wire.decode_pose(room.latest_pose).seq == 6


def test_logs_hold_no_tokens_or_codes(tls):
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        await http.get(f"{server.base_url}/api/room", ssl=pin, headers=auth(room["patient_token"]))
        pub, task = start_publisher(room)
        await asyncio.wait_for(pub.connected.wait(), 5)
        pub.stop()
        await task
        text = LOG.getvalue()
        assert "room_created" in text and "auth_denied" in text
        for secret in (room["doctor_token"], room["patient_token"], room["code"], server.doctor_key):
            assert secret not in text


def test_quic_uplink_datagrams_reach_a_wss_doctor(tls):
    @serve(tls, quic=True)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        ws = await doctor(server, http, pin, room["doctor_token"])
        pub, task = start_publisher(room, "quic")
        await asyncio.wait_for(pub.connected.wait(), 5)
        assert (await until(ws, lambda k, v: k == "state" and v["stream"]))["patient"] == "live"
        done = pub.publish_blob("texture", bytes(150_000))  # reliable, over the stream
        lat = []
        for i in range(30):
            pub.publish_pose(pose(i, pub))
            p = await until(ws, lambda k, v: k == "pose")
            lat.append(time.time_ns() // 1000 - p.capture_us)
            await asyncio.sleep(0.01)
        await asyncio.wait_for(done, 5)
        assert np.median(lat) < 50_000
        pub.stop()
        await task
        assert (await until(ws, lambda k, v: k == "state"))["patient"] == "offline"
        # A bad token over QUIC is refused too.
        bad = parse_invitation(room["invite"].replace(room["patient_token"], "x" * 43))
        with pytest.raises(Refused, match="401"):
            await QuicLink.open(bad, tls_for(bad))
        await ws.close()


def test_a_quic_link_can_trust_the_server_by_a_ca_file(tmp_path):
    """Without a pinned fingerprint the QUIC link verifies the relay against --cafile's CAs
    (a clinic's CA, which issued the server's certificate)."""
    from services.certificates import issue

    ca, cert, key = issue(tmp_path, ("localhost", "127.0.0.1"))

    @serve((cert, key), quic=True)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        inv = parse_invitation(room["invite"].split("&fp=")[0])
        link = await QuicLink.open(inv, tls_for(inv, str(ca)))
        await link.close()


def test_what_the_adapter_reads_of_aiohttp_and_aioquic_is_still_there(tls):
    """adapters.py reads aioquic's state beyond sending and receiving (the certificate a QUIC
    peer showed): an upgrade that moves it fails here, by name."""
    @serve(tls, quic=True)
    async def body(server, http, pin):
        assert server.port != 0  # the port the system chose for port=0
        assert (await http.get(f"{server.base_url}/api/health", ssl=pin)).status == 200
        config = configuration(is_client=True)
        config.verify_mode = ssl.CERT_NONE
        async with connect("127.0.0.1", server.port, configuration=config) as protocol:
            der = peer_certificate_der(protocol)
        assert der is not None and hashlib.sha256(der).hexdigest() == server.fingerprint


def pose_session(path):
    """A 40-frame pose session at path with a 1024² texture with grain (~2 MB as the session's
    PNG) and its confidence -> (texture, confidence, the PNG)."""
    from vrmi.hand import load_hand_model
    from vrmi.recording import SessionWriter
    from vrmi.records import Intrinsics, PoseFrame, SessionHeader
    from vrmi.texture import formats

    model = load_hand_model("right")
    J = model.num_joints
    header = SessionHeader("anny", "right", np.zeros(model.num_betas), 1.0, "model-average",
                           model.joint_names, model.parents, Intrinsics(500, 500, 320, 240, 640, 480), 30.0)
    with SessionWriter(path, header) as w:
        for i in range(40):
            tracked = i != 7
            w.write_pose(PoseFrame(i, i / 30, tracked, 0.9 if tracked else 0.0,
                                   np.tile([0, 0, 0, 1.0], (J, 1)) if tracked else None,
                                   np.array([0, 0, 0.4]) if tracked else None))
        rng = np.random.default_rng(0)
        texture = np.clip(rng.normal([150, 175, 220], 6, (1024, 1024, 3)), 0, 255).astype(np.uint8)
        confidence = np.tile(np.linspace(0, 255, 1024).astype(np.uint8), (1024, 1))
        png = formats.encode(texture, "png")
        w.write_blob(formats.CONFIDENCE, 0.0, formats.encode(confidence, "png"), {"format": "png"})
        w.write_blob(formats.TEXTURE, 0.0, png, {"format": "png"})
    return texture, confidence, png


async def vrmi_upload(path, invite, *more):
    """`vrmi upload path --join invite` in a child process -> (exit status, stdout, stderr)."""
    import subprocess
    import sys

    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "vrmi.cli", "upload", str(path),
                                                "--join", invite, *more, stdout=subprocess.PIPE,
                                                stderr=subprocess.PIPE)
    out, err = await proc.communicate()
    return proc.returncode, out.decode(), err.decode()


def test_vrmi_upload_delivers_a_session(tls, tmp_path):
    from vrmi.texture import formats

    path = tmp_path / "s.mcap"
    texture, confidence, png = pose_session(path)

    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        rc, out, err = await vrmi_upload(path, room["invite"])
        assert rc == 0, (out, err)
        r = await http.get(f"{server.base_url}/api/room", ssl=pin, headers=auth(room["doctor_token"]))
        assert set((await r.json())["blobs"]) == {"model", "texture", "recording", "keyframes"}
        # This session has no key frames: an empty list of the recording's goes, replacing any
        # earlier upload's.
        r = await http.get(f"{server.base_url}/api/room/blob/recording",
                           ssl=pin, headers=auth(room["doctor_token"]))
        poses = await r.read()
        r = await http.get(f"{server.base_url}/api/room/blob/keyframes",
                           ssl=pin, headers=auth(room["doctor_token"]))
        assert r.status == 200 and await r.read() == hashlib.sha256(poses).digest()
        # The texture travels as WebP within the budget, confidence as its alpha.
        r = await http.get(f"{server.base_url}/api/room/blob/texture",
                           ssl=pin, headers=auth(room["doctor_token"]))
        sent = await r.read()
        assert len(png) > 1_500_000 and len(sent) <= 300_000 and sent[8:12] == b"WEBP"
        got = formats.decode(sent)
        assert got.shape == (1024, 1024, 4)
        assert np.abs(got[..., :3].astype(int) - texture).mean() < 6
        assert np.abs(got[..., 3].astype(int) - confidence).max() <= 2
        r = await http.get(f"{server.base_url}/api/room/blob/recording",
                           ssl=pin, headers=auth(room["doctor_token"]))
        data = await r.read()
        frames, offset = [], 0
        while offset < len(data):
            n = 23 + 4 * data[offset + 22]
            frames.append(wire.decode_pose(data[offset:offset + n]))
            offset += n
        assert len(frames) == 40 and not frames[7].tracked and frames[8].capture_us == round(8 / 30 * 1e6)


# --- review fixes --------------------------------------------------------------------------


def test_wrong_codes_are_throttled_per_client():
    from vrmi.streaming.registry import CODE_FAILURES_TOTAL_PER_MINUTE

    reg = Registry()
    _, _, _, code = reg.create_room()
    statuses = []
    for _ in range(25):
        with pytest.raises(AuthError) as e:
            reg.redeem("AAAA-AAAA", client="203.0.113.9")
        statuses.append(e.value.status)
    assert statuses[:20] == [401] * 20 and set(statuses[20:]) == {429}
    # Another address is not locked out by the first one's wrong codes.
    assert reg.redeem(code, client="198.51.100.7")
    # An overall cap still holds against many addresses.
    for i in range(CODE_FAILURES_TOTAL_PER_MINUTE):
        with pytest.raises(AuthError):
            reg.redeem("AAAA-AAAA", client=f"10.0.{i // 250}.{i % 250}")
    with pytest.raises(AuthError) as e:
        reg.redeem("AAAA-AAAA", client="192.0.2.1")
    assert e.value.status == 429


def test_prune_forgets_rooms_no_token_opens():
    reg = Registry(token_ttl_s=0.1)
    room, *_ = reg.create_room()
    keep = Registry(token_ttl_s=3600)
    kept, *_ = keep.create_room()
    assert keep.prune() == [] and kept.id in keep.rooms
    time.sleep(0.15)
    assert reg.prune() == [room]
    assert room.id not in reg.rooms


def test_a_blob_wrong_when_whole_is_asked_for_again():
    room = Room("r")
    blob = bytes(range(256)) * (2 * wire.CHUNK_SIZE // 256 + 10)
    digest = hashlib.sha256(blob).digest()
    room.on_patient_message(wire.encode_control({"kind": "offer", "blob": "model", "size": len(blob),
                                                 "sha256": digest.hex()}))
    # Chunks that each match their own hash, but not the whole blob's SHA-256.
    wrong = [bytearray(c) for c in wire.split_blob("model", bytes(len(blob)))]
    replies = []
    for c in wrong:
        c[16:48] = digest
        replies += room.on_patient_message(bytes(c))
    assert len(replies) == 1
    need = wire.decode_control(replies[0])
    assert need["kind"] == "need" and need["missing"] == [0, 1, 2] and need["sha256"] == digest.hex()
    assert room.stats["rejected"] == 1 and "model" not in room.blobs
    for c in wire.split_blob("model", blob):
        replies = room.on_patient_message(c)
    assert wire.decode_control(replies[0])["kind"] == "stored" and room.blobs["model"].data == blob


async def patient_ws(server, http, pin, token):
    return await http.ws_connect(f"wss://127.0.0.1:{server.port}/ws/patient", ssl=pin, headers=auth(token))


async def closed_with(ws, timeout=5.0):
    """Read until the socket closes; -> the code the server closed it with."""
    while True:
        msg = await asyncio.wait_for(ws.receive(), timeout)
        if msg.type == aiohttp.WSMsgType.CLOSE:
            return msg.data
        if msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
            return ws.close_code


def test_closing_a_room_ends_its_connections(tls):
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        doc = await doctor(server, http, pin, room["doctor_token"])
        pat = await patient_ws(server, http, pin, room["patient_token"])
        await until(doc, lambda k, v: k == "state" and v["patient"] == "live")
        r = await http.delete(f"{server.base_url}/api/room", ssl=pin, headers=auth(room["doctor_token"]))
        assert r.status == 200
        await until(doc, lambda k, v: k == "closed")
        assert await closed_with(doc) == 4403
        assert await closed_with(pat) == 4403


def test_revoked_and_expired_tokens_end_open_connections(tls):
    @serve(tls, token_ttl_s=1.0)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        r = server.registry.rooms[room["room"]]
        doc = await doctor(server, http, pin, room["doctor_token"])
        await until(doc, lambda k, v: k == "state")
        server.registry.revoke(r, "doctor")
        await server.sweep()
        assert await closed_with(doc) == 4403
        # Expiry: the room goes (no token opens it any more), and its patient with it.
        pat = await patient_ws(server, http, pin, room["patient_token"])
        for _ in range(100):
            if r.patient is not None:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(1.1)
        await server.sweep()
        assert await closed_with(pat) == 4403
        assert room["room"] not in server.registry.rooms


def test_a_reinvite_during_the_handshake_keeps_the_old_patient_out(tls):
    class Racing(Registry):
        """Reinvites the room just after the patient's check before the handshake, so that
        the reinvite lands between that check and the attach."""
        race = True

        def authorize(self, token, scope):
            room = super().authorize(token, scope)
            if scope == PATIENT and self.race:
                self.race = False
                self.reinvite(room)
            return room

    @serve(tls, registry_type=Racing)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        r = server.registry.rooms[room["room"]]
        pat = await patient_ws(server, http, pin, room["patient_token"])
        assert await closed_with(pat) == 4403
        assert r.patient is None and not r.connections


def test_a_newer_blob_drops_the_chunks_still_queued_of_the_older(tls):
    """A texture update published while the last is still being sent: the old one's
    chunks are not sent after it (the relay would reject them, the new one would wait),
    while another blob's queued chunks still go."""
    @serve(tls)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        r = server.registry.rooms[room["room"]]
        pub, task = start_publisher(room)
        old, model = bytes(40 * wire.CHUNK_SIZE), b"\x02" * (20 * wire.CHUNK_SIZE)
        pub.publish_blob("texture", old)
        stored_model = pub.publish_blob("model", model)
        while pub.stats["chunks_sent"] < 2:
            await asyncio.sleep(0)
        newer = b"\x01" * (3 * wire.CHUNK_SIZE - 5)
        await asyncio.wait_for(pub.publish_blob("texture", newer), 10)
        await asyncio.wait_for(stored_model, 10)
        assert r.blobs["texture"].data == newer and r.blobs["model"].data == model
        assert r.stats["blobs_stored:texture"] == 1  # the old one was still being sent
        assert r.stats["rejected"] == 0  # and none of its chunks came after the newer's offer
        pub.stop()
        await task


def test_uploads_past_the_relays_memory_are_refused_until_a_room_closes(tls):
    """All rooms share the relay's upload memory (1 MiB here). A second room's 700 kB texture
    is refused at its offer, with the reason, while that room's poses go on; closing the first
    room gives its memory back, and the same texture is then taken."""
    @serve(tls, blob_memory=1 << 20)
    async def body(server, http, pin):
        first, second = await new_room(server, http, pin), await new_room(server, http, pin)
        pub_a, task_a = start_publisher(first)
        await asyncio.wait_for(pub_a.publish_blob("texture", bytes(700_000)), 10)
        pub_b, task_b = start_publisher(second)
        texture = b"\x01" * 700_000
        with pytest.raises(BlobRefused, match=r"the texture \(700000 bytes\) was refused: the relay's "
                                              r"memory for uploads is full; try again later$"):
            await asyncio.wait_for(pub_b.publish_blob("texture", texture), 10)
        assert pub_b.stats["chunks_sent"] == 0  # refused whole, at the offer
        ws = await doctor(server, http, pin, second["doctor_token"])
        pub_b.publish_pose(pose(1, pub_b))
        assert (await until(ws, lambda k, v: k == "pose")).seq == 1
        r = await http.delete(f"{server.base_url}/api/room", ssl=pin, headers=auth(first["doctor_token"]))
        assert r.status == 200
        assert server.registry.blob_memory.used == 0
        await asyncio.wait_for(pub_b.publish_blob("texture", texture), 10)
        assert server.registry.blob_memory.used == len(texture)
        r = await http.get(f"{server.base_url}/api/room/blob/texture",
                           ssl=pin, headers=auth(second["doctor_token"]))
        assert await r.read() == texture
        for pub, task in ((pub_a, task_a), (pub_b, task_b)):
            pub.stop()
            await asyncio.gather(task, return_exceptions=True)


def test_a_room_holds_each_blob_once_in_the_relays_memory(monkeypatch):
    """A newer version is reserved whole beside the stored one while it arrives, the older is
    given back once the newer is stored; an upload given up for a newer one, or for the stored
    one offered again, or left when the patient has been silent for PARTIAL_IDLE_S frees its
    reservation; a closed room gives back everything, and messages that reach it while its
    connections are being ended hold nothing again."""
    import vrmi.streaming.registry as registry_module

    registry = Registry(blob_memory=1 << 20)
    room, *_ = registry.create_room()
    room.on_patient_message(wire.encode_control({"kind": "hello", "stream": STREAM}))

    def upload(data, whole=True, name="texture", into=room):
        digest = hashlib.sha256(data).digest()
        replies = into.on_patient_message(wire.encode_control(
            {"kind": "offer", "blob": name, "size": len(data), "sha256": digest.hex()}))
        missing = wire.decode_control(replies[0])["missing"] if replies else []
        chunks = wire.split_blob(name, data)
        for i in missing if whole else missing[:1]:
            into.on_patient_message(chunks[i])
        return replies

    stored = bytes(300_000)
    upload(stored)
    assert registry.blob_memory.used == 300_000
    upload(b"\x01" * 200_000, whole=False)  # arriving beside the stored one
    assert registry.blob_memory.used == 500_000
    upload(stored)  # the stored version again: the other is given up
    assert registry.blob_memory.used == 300_000
    upload(b"\x01" * 200_000, whole=False)
    upload(b"\x02" * 100_000)  # replaces both
    assert registry.blob_memory.used == 100_000 and len(room.blobs["texture"].data) == 100_000
    # Two uploads arriving, one waiting its turn behind the other: kept while the patient
    # is heard from (pings, chunks of the other), dropped once it has been silent too long.
    monkeypatch.setattr(registry_module, "PARTIAL_IDLE_S", 0.3)
    upload(bytes(150_000), whole=False, name="recording")
    upload(bytes(100_000), whole=False, name="model")
    for _ in range(4):
        time.sleep(0.15)
        room.on_patient_message(wire.encode_control({"kind": "ping", "t": 1}))
        registry.prune()
    assert registry.blob_memory.used == 350_000
    time.sleep(0.4)
    registry.prune()
    assert registry.blob_memory.used == 100_000 and room.stats["rejected"] == 0
    registry.close_room(room)
    assert registry.blob_memory.used == 0
    assert upload(bytes(1000), name="model") == [] and registry.blob_memory.used == 0
    assert room.blobs == {}


def test_vrmi_upload_says_the_relay_refused_it(tls, tmp_path):
    """A relay without the memory for a session: upload names the session, the blob and the
    reason, and exits non-zero at once instead of waiting out its timeout."""
    path = tmp_path / "s.mcap"
    pose_session(path)

    @serve(tls, blob_memory=64 << 10)
    async def body(server, http, pin):
        room = await new_room(server, http, pin)
        start = time.monotonic()
        rc, out, err = await vrmi_upload(path, room["invite"], "--timeout", "25")
        assert rc == 2 and time.monotonic() - start < 20, (rc, out, err)
        assert err.startswith(f"vrmi upload: error: {path}: not delivered: the "), err
        assert ") was refused: larger than this relay takes for uploads (0.0625 MiB)" in err, err
        assert len(err.splitlines()) == 1, err
