"""An independent gRPC client (Python grpcio) sends the replay an Insert message that is not
a protobuf InsertRequest at all; the replay must answer INVALID_ARGUMENT, not end the stream
quietly. Usage: python3 tests/raw_insert.py HOST:PORT"""
import sys

import grpc

channel = grpc.insecure_channel(sys.argv[1])
insert = channel.stream_stream("/escape.v1.Replay/Insert")  # raw bytes both ways
try:
    for answer in insert(iter([b"\xff\xff\xff\xff\x0f garbage"]), timeout=10):
        print(f"an answer to garbage: {answer!r}")
        sys.exit(1)
    print("the stream ended with OK and no answer")
    sys.exit(1)
except grpc.RpcError as e:
    print(f"{e.code().name}: {e.details()}")
    sys.exit(0 if e.code() == grpc.StatusCode.INVALID_ARGUMENT else 1)
