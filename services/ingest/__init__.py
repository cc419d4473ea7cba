"""`kinestream ingest`: IMC1 UDP datagrams (shared/protocol/imocap-udp-v1.md) -> Zenoh batches.

Pure cores: `protocol` (parser), `tracker` (seq accounting), `batcher` (batching policy),
`health` (statistics); edge: `service` (socket + Zenoh), `app` (CLI).
"""
