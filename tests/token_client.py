"""An independent gRPC client (Python grpcio) against an escape server started with
--token-file: the right bearer token gets an answer, none or a wrong one UNAUTHENTICATED, and
gRPC health answers without one (probes). Usage: python3 tests/token_client.py HOST:PORT
METHOD TOKEN, METHOD a unary method taking an empty request (e.g. /escape.v1.Replay/Info)."""
import sys

import grpc

addr, method, token = sys.argv[1], sys.argv[2], sys.argv[3]
channel = grpc.insecure_channel(addr)
call = channel.unary_unary(method)  # raw bytes both ways: an empty message is b""


def code(metadata):
    try:
        call(b"", metadata=metadata, timeout=10)
        return "OK"
    except grpc.RpcError as e:
        return e.code().name


results = {
    "right": code([("authorization", f"Bearer {token}")]),
    "none": code(None),
    "wrong": code([("authorization", "Bearer " + "x" * len(token))]),
    "health": "OK",
}
try:
    channel.unary_unary("/grpc.health.v1.Health/Check")(b"", timeout=10)
except grpc.RpcError as e:
    results["health"] = e.code().name
print(" ".join(f"{k}={v}" for k, v in results.items()))
ok = results == {"right": "OK", "none": "UNAUTHENTICATED", "wrong": "UNAUTHENTICATED", "health": "OK"}
sys.exit(0 if ok else 1)
