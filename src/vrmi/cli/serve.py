"""vrmi serve: the relay server that hosts inspection rooms (HTTPS + WSS, optional QUIC)."""

from __future__ import annotations

import asyncio
import sys

from vrmi.streaming.limits import Limits


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="host inspection rooms for doctors and patients",
                       description="Serve the doctor's page and relay live hand poses over TLS. "
                                   "Prints a doctor link (keep it private) that creates rooms.")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8443, help="TCP port for HTTPS/WSS (and UDP for QUIC)")
    p.add_argument("--public-host", help="host name for links, when it differs from --host")
    p.add_argument("--cert", help="PEM certificate; default: a self-signed one made on first run")
    p.add_argument("--key", help="PEM private key for --cert")
    p.add_argument("--no-quic", action="store_true", help="do not open the QUIC (UDP) uplink")
    p.add_argument("--token-ttl-h", type=float, default=12.0, help="room token lifetime, hours")
    p.add_argument("--upload-memory-mib", type=int, default=2048,
                   help="memory for what patients upload (hand model, texture, recording, key "
                        "frames), all rooms together; an upload past it is refused (default 2048)")
    p.add_argument("--max-connections", type=int, default=Limits.max_connections,
                   help="HTTPS/WSS connections held at once; past it a new one is answered 503 "
                        f"(default {Limits.max_connections}; keep it under the open-files limit)")
    p.add_argument("--max-connections-per-address", type=int, default=Limits.max_connections_per_address,
                   help="connections from one client address; past it 429 (default "
                        f"{Limits.max_connections_per_address}; a --trusted-proxy is exempt)")
    p.add_argument("--trusted-proxy", action="append", default=[], metavar="ADDR",
                   help="a reverse proxy (address or network) whose X-Forwarded-For / Forwarded "
                        "client address is believed, for the wrong-code throttle; repeatable")
    p.add_argument("--create-room", action="store_true",
                   help="create one room at start and print its doctor link and invitation")


def run(args) -> int:
    from vrmi.errors import VrmiError
    from vrmi.streaming.guard import TrustedProxies

    if bool(args.cert) != bool(args.key):
        raise VrmiError("--cert and --key go together")
    if not 0 <= args.port <= 65535:
        raise VrmiError(f"--port {args.port}: not a port")
    if args.upload_memory_mib < 1:
        raise VrmiError(f"--upload-memory-mib {args.upload_memory_mib}: at least 1")
    for flag in ("max_connections", "max_connections_per_address"):
        if getattr(args, flag) < 1:
            raise VrmiError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: at least 1")
    try:
        TrustedProxies(args.trusted_proxy)
    except ValueError as e:
        raise VrmiError(f"--trusted-proxy: {e}") from None
    asyncio.run(_serve(args))
    return 0


async def _serve(args) -> None:
    from pathlib import Path

    from vrmi.streaming.log import setup_logging
    from vrmi.streaming.rooms import Registry
    from vrmi.streaming.server import RelayServer
    from vrmi.streaming.tls import ensure_self_signed

    setup_logging()
    hosts = tuple(h for h in (args.host, args.public_host) if h and h not in ("0.0.0.0", "::"))
    cert, key = (Path(args.cert), Path(args.key)) if args.cert else ensure_self_signed(hosts=hosts)
    registry = Registry(args.token_ttl_h * 3600, blob_memory=args.upload_memory_mib << 20)
    limits = Limits(max_connections=args.max_connections,
                    max_connections_per_address=args.max_connections_per_address)
    server = RelayServer(cert, key, args.host, args.port, registry, public_host=args.public_host,
                         limits=limits, trusted_proxies=args.trusted_proxy)
    await server.start()
    quic = None
    if not args.no_quic:
        from vrmi.streaming.quic_relay import QuicRelay

        quic = QuicRelay(server)
        await quic.start()
    # Secrets go to stdout for the operator, never into the structured log (stderr).
    print(f"doctor key: {server.base_url}/#key={server.doctor_key}", flush=True)
    if args.create_room:
        room, doctor, patient, code = server.registry.create_room()
        print(f"doctor: {server.doctor_link(doctor)}\npatient: {server.invite_link(patient)}\n"
              f"code: {code}", flush=True)
    try:
        await asyncio.Event().wait()
    finally:
        if quic:
            quic.stop()
        await server.stop()
        sys.stdout.flush()
