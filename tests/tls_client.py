"""An independent gRPC client (Python grpcio) against an escape server started with TLS,
mutual TLS and a token file: TLS with a client certificate and the right token gets an
answer; plaintext gets none; TLS without a token or with a wrong one is UNAUTHENTICATED;
TLS without a client certificate is refused in the handshake; gRPC health answers over TLS
without a token (probes). With --actor-token, that token is answered on METHOD and refused
(PERMISSION_DENIED) on --full-only.

Usage: python3 tests/tls_client.py HOST:PORT METHOD --certs DIR --token TOKEN
       [--actor-token TOKEN --full-only METHOD2]
METHOD is a unary method whose empty request is valid (e.g. /escape.v1.Replay/Info).
Prints one line `name=CODE ...` and exits 0 when every answer is the expected one."""
import argparse
import os
import sys

# The refused handshakes below are expected: no C-core log lines for them.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")
import grpc  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("addr")
p.add_argument("method")
p.add_argument("--certs", required=True, help="the folder `escape certs` wrote")
p.add_argument("--token", required=True)
p.add_argument("--actor-token")
p.add_argument("--full-only", help="a method an actor's token may not call")
p.add_argument("--name", default="localhost", help="the name the server's certificate is checked against")
a = p.parse_args()


def read(name):
    with open(f"{a.certs}/{name}", "rb") as f:
        return f.read()


ca, cert, key = read("ca.pem"), read("client.pem"), read("client-key.pem")
options = [("grpc.ssl_target_name_override", a.name), ("grpc.default_authority", a.name)]


def code(channel, method, metadata):
    try:
        channel.unary_unary(method)(b"", metadata=metadata, timeout=10)
        return "OK"
    except grpc.RpcError as e:
        return e.code().name


def bearer(t):
    return [("authorization", f"Bearer {t}")]


mutual = grpc.secure_channel(a.addr, grpc.ssl_channel_credentials(ca, key, cert), options)
no_client_cert = grpc.secure_channel(a.addr, grpc.ssl_channel_credentials(ca), options)
plaintext = grpc.insecure_channel(a.addr)

results = {
    "tls_token": code(mutual, a.method, bearer(a.token)),
    "plaintext": code(plaintext, a.method, bearer(a.token)),
    "tls_no_token": code(mutual, a.method, None),
    "tls_wrong_token": code(mutual, a.method, bearer("x" * len(a.token))),
    "tls_no_client_cert": code(no_client_cert, a.method, bearer(a.token)),
    "health_tls": code(mutual, "/grpc.health.v1.Health/Check", None),
}
expected = {
    "tls_token": "OK",
    "plaintext": "UNAVAILABLE",
    "tls_no_token": "UNAUTHENTICATED",
    "tls_wrong_token": "UNAUTHENTICATED",
    "tls_no_client_cert": "UNAVAILABLE",
    "health_tls": "OK",
}
if a.actor_token:
    results["actor_token"] = code(mutual, a.method, bearer(a.actor_token))
    expected["actor_token"] = "OK"
if a.actor_token and a.full_only:
    results["actor_token_full_only"] = code(mutual, a.full_only, bearer(a.actor_token))
    expected["actor_token_full_only"] = "PERMISSION_DENIED"
print(" ".join(f"{k}={v}" for k, v in results.items()))
sys.exit(0 if results == expected else 1)
