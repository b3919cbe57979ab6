"""Live remote inspection: the wire format, TLS, rooms, the relay server and the patient's links.

One module per protocol object: errors (every streaming error), wire (bytes), tls
(certificates), rooms (tokens and room state), server (the HTTPS + WSS relay), quic_relay
(its QUIC side), invitation (links, codes, trust), ws_link and quic_link (the patient's two
transports), publisher (the patient's stream across reconnections), adapters (what is read of
aiohttp's and aioquic's state), quic_config (QUIC settings both ends share), log (the relay's
JSON log). What runs the pose pipeline for a stream is vrmi.pipeline's.
"""
