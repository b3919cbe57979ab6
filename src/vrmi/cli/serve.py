"""vrmi serve: the clinic's server: records, accounts, audit, encrypted storage, the relay."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

from vrmi.streaming.limits import Limits


def add_parser(sub) -> None:
    from vrmi.clinic.config import data_dir_default

    p = sub.add_parser("serve", help="the clinic's server: patients, visits, recordings, live rooms",
                       description="Serve the clinic: clinicians sign in, patients' devices join "
                                   "visits by invitation, every recording is kept encrypted and every "
                                   "access audited. Add the first clinician with `vrmi clinician add`.")
    p.add_argument("--data", type=Path, default=data_dir_default(),
                   help="the server's data folder: database, objects, keys (default $VRMI_DATA_DIR, "
                        f"else {data_dir_default()})")
    p.add_argument("--database", help="postgresql://USER@HOST/DB for a clinic's database "
                                      "(default: SQLite in --data)")
    p.add_argument("--master-key-file", type=Path,
                   help="the master key (64 hex digits); default $VRMI_MASTER_KEY, else "
                        "DATA/master.key, made on first start")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8443, help="TCP port for HTTPS/WSS (and UDP for QUIC)")
    p.add_argument("--public-host", help="host name for links, when it differs from --host")
    p.add_argument("--cert", type=Path, help="PEM certificate; default: a self-signed one in DATA/tls")
    p.add_argument("--key", type=Path, help="PEM private key for --cert")
    p.add_argument("--no-quic", action="store_true", help="do not open the QUIC (UDP) uplink")
    p.add_argument("--idle-minutes", type=float, default=15.0,
                   help="sign a clinician out after this long without a request (default 15)")
    p.add_argument("--invite-days", type=float, default=7.0,
                   help="how long a visit's invitation can be redeemed (default 7 days)")
    p.add_argument("--retention-days", type=float,
                   help="delete recordings older than this, each deletion audited (default: keep)")
    p.add_argument("--broker", help="nats://HOST:PORT: live frames cross to the other instances "
                                    "on the same database (default: one instance)")
    p.add_argument("--upload-memory-mib", type=int, default=2048,
                   help="memory for uploads arriving, all rooms together (default 2048)")
    p.add_argument("--max-connections", type=int, default=Limits.max_connections,
                   help=f"HTTPS/WSS connections held at once (default {Limits.max_connections})")
    p.add_argument("--max-connections-per-address", type=int, default=Limits.max_connections_per_address,
                   help=f"connections from one address (default {Limits.max_connections_per_address})")
    p.add_argument("--trusted-proxy", action="append", default=[], metavar="ADDR",
                   help="a reverse proxy whose forwarded client address is believed; repeatable")
    p.add_argument("--job-workers", type=int, default=1,
                   help="processes that turn uploaded videos into sessions (default 1)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="tls://HOST:PORT of a Dask scheduler: the jobs run on its `vrmi worker`s "
                        "instead (tcp:// on loopback only)")
    add_dask_tls(p)


def add_dask_tls(p) -> None:
    """The Dask wire's mutual TLS, the same flags for `vrmi serve` and `vrmi worker`."""
    p.add_argument("--dask-ca", type=Path, help="PEM: the CA that signs the cluster's certificates")
    p.add_argument("--dask-cert", type=Path, help="PEM: this party's certificate, signed by --dask-ca")
    p.add_argument("--dask-key", type=Path, help="PEM: the private key of --dask-cert")


def dask_tls(args):
    from vrmi.clinic.pools import DaskTls
    from vrmi.errors import VrmiError

    given = [args.dask_ca, args.dask_cert, args.dask_key]
    if any(given) and not all(given):
        raise VrmiError("--dask-ca, --dask-cert and --dask-key go together")
    return DaskTls(*given) if all(given) else None


def config(args):
    from vrmi.clinic.server import ClinicConfig
    from vrmi.errors import VrmiError
    from vrmi.streaming.guard import TrustedProxies

    if bool(args.cert) != bool(args.key):
        raise VrmiError("--cert and --key go together")
    if not 0 <= args.port <= 65535:
        raise VrmiError(f"--port {args.port}: not a port")
    for flag in ("idle_minutes", "invite_days", "upload_memory_mib", "max_connections",
                 "max_connections_per_address", "job_workers"):
        if not getattr(args, flag) > 0:
            raise VrmiError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: more than 0")
    if args.retention_days is not None and not args.retention_days > 0:
        raise VrmiError(f"--retention-days {args.retention_days}: more than 0")
    if args.scheduler:
        from vrmi.clinic.pools import check_scheduler

        check_scheduler(args.scheduler, dask_tls(args))
    try:
        TrustedProxies(args.trusted_proxy)
    except ValueError as e:
        raise VrmiError(f"--trusted-proxy: {e}") from None
    return ClinicConfig(
        data=args.data, database=args.database, master_key_file=args.master_key_file,
        host=args.host, port=args.port, public_host=args.public_host, cert=args.cert, key=args.key,
        quic=not args.no_quic, idle_s=args.idle_minutes * 60, invite_ttl_s=args.invite_days * 86400,
        broker=args.broker, retention_days=args.retention_days, upload_memory=args.upload_memory_mib << 20,
        limits=Limits(max_connections=args.max_connections,
                      max_connections_per_address=args.max_connections_per_address),
        trusted_proxies=tuple(args.trusted_proxy), job_workers=args.job_workers,
        scheduler=args.scheduler, scheduler_tls=dask_tls(args))


def run(args) -> int:
    asyncio.run(_serve(config(args)))
    return 0


async def _serve(cfg) -> None:
    from vrmi.clinic import accounts
    from vrmi.clinic.server import ClinicServer
    from vrmi.streaming.log import setup_logging

    setup_logging()
    server = ClinicServer(cfg)  # a wrong master key or an unreachable database stops here
    await server.start()
    print(f"clinic: {server.base_url}/\ncertificate sha256: {server.relay.fingerprint}\n"
          f"data: {cfg.data}", flush=True)
    with server.clinic.db.session() as s:
        if not accounts.list_clinicians(s):
            print(f"no clinician yet: add the first with  vrmi clinician add USERNAME --name "
                  f"'Dr ...' --admin --data {cfg.data}", flush=True)
    try:
        await asyncio.Event().wait()
    finally:
        await server.stop()
        sys.stdout.flush()
