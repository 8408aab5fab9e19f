#!/usr/bin/env python3
"""Independent check of an exported model, run by learn/tests/onnx.rs with <repo>/.venv/bin/python3.

usage: onnx_check.py MODEL.onnx [--io IO.json]

- onnx.checker.check_model(full_check=True) (structure, opset, shape inference);
- the graph has one float input and one float output of shape [batch, N] with a symbolic batch dimension;
- prints the metadata as `key=value` lines;
- with --io: runs Python onnxruntime on the JSON file's "rows" ([batch][in]) and compares with its
  "expected" ([batch][out]) within "tol" (absolute, times max(1, |expected|)).
Exit 0 when every check passes; otherwise the failing check on stderr and exit 1.
"""
import json
import sys

import numpy as np
import onnx


def fail(msg):
    print(f"onnx_check: {msg}", file=sys.stderr)
    sys.exit(1)


def shape_of(vi):
    t = vi.type.tensor_type
    if t.elem_type != onnx.TensorProto.FLOAT:
        fail(f"{vi.name} is not float32 (elem_type {t.elem_type})")
    return [d.dim_param if d.HasField("dim_param") else d.dim_value for d in t.shape.dim]


def main():
    args = sys.argv[1:]
    if not args or args[0] in ("-h", "--help"):
        print(__doc__)
        sys.exit(0 if args else 2)
    path = args[0]
    io_path = args[args.index("--io") + 1] if "--io" in args else None

    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    g = model.graph
    if len(g.input) != 1 or len(g.output) != 1:
        fail(f"{len(g.input)} inputs and {len(g.output)} outputs, expected one of each")
    for vi in (g.input[0], g.output[0]):
        s = shape_of(vi)
        if len(s) != 2 or not isinstance(s[0], str) or not s[0] or not isinstance(s[1], int) or s[1] <= 0:
            fail(f"{vi.name} has shape {s}, expected [batch, N] with a symbolic batch")
        print(f"{vi.name}: {s}")
    print(f"ir_version={model.ir_version} opset={[(o.domain, o.version) for o in model.opset_import]}")
    for p in model.metadata_props:
        print(f"{p.key}={p.value}")

    if io_path:
        import onnxruntime as ort

        with open(io_path) as f:
            io = json.load(f)
        rows = np.asarray(io["rows"], dtype=np.float32)
        expected = np.asarray(io["expected"], dtype=np.float32)
        tol = float(io.get("tol", 1e-4))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        got = sess.run(None, {g.input[0].name: rows})[0]
        if got.shape != expected.shape:
            fail(f"onnxruntime gave shape {got.shape}, expected {expected.shape}")
        err = np.abs(got - expected) / np.maximum(1.0, np.abs(expected))
        worst = float(err.max())
        if not worst <= tol:
            fail(f"onnxruntime {ort.__version__} differs from the reference by {worst:.3g} > {tol}")
        print(f"onnxruntime {ort.__version__}: {rows.shape[0]} rows match the reference (max error {worst:.3g})")
    print("onnx_check: ok")


if __name__ == "__main__":
    main()
