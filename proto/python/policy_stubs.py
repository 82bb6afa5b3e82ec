"""The policy contract's Python stubs, compiled on the fly from proto/.

For the project's Python clients of the contract (the benchmark peer in
scripts/peer/, the trainer's parity check in train/). grpcio-tools compiles
tacsushi/policy/v1/policy.proto into a temporary directory that is removed at
exit, so no generated code is checked in and it can never drift from the
.proto the Rust crates build from.
"""

import atexit
import shutil
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parents[1]
POLICY_PROTO = "tacsushi/policy/v1/policy.proto"


def load(prefix: str = "tacsushi-stubs-"):
    """Returns (policy_pb2, policy_pb2_grpc); raises RuntimeError when protoc fails."""
    from grpc_tools import protoc

    out = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    rc = protoc.main(["protoc", f"-I{PROTO_ROOT}", f"--python_out={out}", f"--grpc_python_out={out}",
                      str(PROTO_ROOT / POLICY_PROTO)])
    if rc != 0:
        raise RuntimeError(f"grpc_tools.protoc failed on {PROTO_ROOT / POLICY_PROTO} (exit {rc})")
    sys.path.insert(0, str(out))
    from tacsushi.policy.v1 import policy_pb2, policy_pb2_grpc  # noqa: E402

    return policy_pb2, policy_pb2_grpc
