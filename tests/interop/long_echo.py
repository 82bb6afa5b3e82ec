"""Sends requests whose client-chosen names are huge, through Python's grpcio
with its default limits, and reports the status each one got.

A server that echoes such names whole puts megabytes in the `grpc-message`
header; grpcio then reports RESOURCE_EXHAUSTED (metadata over its limit)
instead of the server's INVALID_ARGUMENT. Prints one JSON object on stdout:

    {"predict_unknown_camera": {"code": "...", "details_bytes": N, "details": "<first 300 chars>"},
     "session_actuator_names": {...}}

`tests/interop.rs` runs it against a live server. Usage: long_echo.py HOST:PORT
Exit codes: 0 ran (whatever the statuses), 1 a call unexpectedly succeeded,
2 no connection.
"""

import argparse
import json
import sys

import grpc
from google.protobuf import descriptor_pool, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from reflect_call import SERVICE, method_stub, observation

NAME_BYTES = 1 << 20


def report(error):
    details = error.details() or ""
    return {"code": error.code().name, "details_bytes": len(details.encode()), "details": details[:300]}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("target", help="HOST:PORT of the server (plain HTTP/2)")
    args = parser.parse_args()
    # Default limits, except for the request size: the names must reach the server.
    options = [("grpc.enable_http_proxy", 0), ("grpc.max_send_message_length", 64 << 20)]
    with grpc.insecure_channel(args.target, options=options) as channel:
        try:
            grpc.channel_ready_future(channel).result(timeout=10)
        except grpc.FutureTimeoutError:
            print(f"long_echo: cannot connect to {args.target} within 10 s", file=sys.stderr)
            return 2
        pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
        get_spec_cls, get_spec = method_stub(channel, pool, SERVICE, "GetSpec", None)
        spec = get_spec(get_spec_cls())
        out = {}

        predict_cls, predict = method_stub(channel, pool, SERVICE, "Predict", None)
        request = observation(predict_cls, spec)
        request.observation.images[0].camera = "c" * NAME_BYTES
        try:
            predict(request)
            print("long_echo: Predict with an unknown camera succeeded", file=sys.stderr)
            return 1
        except grpc.RpcError as e:
            out["predict_unknown_camera"] = report(e)

        method = pool.FindServiceByName(SERVICE).FindMethodByName("Session")
        request_cls = message_factory.GetMessageClass(method.input_type)
        response_cls = message_factory.GetMessageClass(method.output_type)
        session = channel.stream_stream(
            f"/{SERVICE}/Session",
            request_serializer=request_cls.SerializeToString,
            response_deserializer=response_cls.FromString,
        )
        open_request = request_cls()
        open_request.open.instruction = "shape the rice ball"
        open_request.open.actuator_names.extend(f"{i:04d}" + "a" * 1000 for i in range(1000))
        try:
            for response in session(iter([open_request]), timeout=10):
                print(f"long_echo: Session open answered {response}", file=sys.stderr)
                return 1
            print("long_echo: Session open ended with OK", file=sys.stderr)
            return 1
        except grpc.RpcError as e:
            out["session_actuator_names"] = report(e)
    json.dump(out, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
