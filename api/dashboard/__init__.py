"""The web dashboard: server-rendered pages whose scripts read and drive the v1 JSON API (no data logic here)."""
