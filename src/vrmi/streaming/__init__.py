"""Live remote inspection: the wire format, TLS, rooms, the relay server and the patient's links.

One module per protocol object: errors (every streaming error), wire (bytes), tls
(certificates), rooms (tokens and room state), outbox (a doctor's messages still to send),
server (the HTTPS + WSS relay), quic_relay (its QUIC side), invitation (links, codes, trust),
ws_link and quic_link (the patient's two transports), publisher (the patient's stream across
reconnections), adapters (what is read of aioquic's state), quic_config (QUIC settings both
ends share), log (the relay's JSON log), limits (every size, count, rate and timeout the relay
enforces; docs/limits.md), guard (the connection caps, rates and trusted proxies that apply
them). What runs the pose pipeline for a stream is vrmi.pipeline's.
"""
