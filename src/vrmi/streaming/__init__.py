"""Live remote inspection: the wire format, TLS, rooms, the relay server and the uplinks.

Layers, one module each: wire (bytes), tls (certificates), rooms (tokens and
room state), server (HTTPS + WSS relay, and QUIC through quic), uplink (the
patient's side of both transports). What runs the pose pipeline for a stream is
vrmi.pipeline's.
"""
