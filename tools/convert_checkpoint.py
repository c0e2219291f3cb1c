#!/usr/bin/env python3
"""Convert an AEGIS-Net / KPConv-PyTorch checkpoint to aegis safetensors weights.

The authors' checkpoints (``checkpoints/chkp_0500.tar`` and the like) are ``torch.save`` dicts
holding ``model_state_dict``. aegis names its tensors exactly as those state_dicts do, so the
conversion is a name-for-name copy; this script only refuses a checkpoint that does not fit.

Usage::

    aegis init --preset paper --out paper_init.safetensors       # the names and shapes expected
    python tools/convert_checkpoint.py Log_2021-06-16_02-42-30/checkpoints/chkp_0500.tar \\
        stage1.safetensors --like paper_init.safetensors [--limits 26,31,38,41,39]

``--like`` is any weights file written by ``aegis init`` (use ``--no-attention`` there for a
PRNet checkpoint): its names and shapes are the model's. A stage-1 checkpoint holds the KP-FCNN
only (336 tensors), a stage-2 checkpoint the head only (53); every name of the networks present
must be there with the right shape, and no other name may appear. ``num_batches_tracked``
counters may be absent. ``--limits`` records calibrated neighbour limits (one per level) in the
file's metadata.

Requires Python 3.8+, PyTorch (1.13 or newer for ``weights_only``) and NumPy; aegis itself never
needs them. The checkpoint is read with ``torch.load(..., map_location="cpu",
weights_only=True)``, which never unpickles arbitrary objects. Kernel points are copied verbatim:
the learned weights belong to those exact positions.
"""

import argparse
import json
import os
import struct
import sys

# Prefixes of the KP-FCNN's names; every other name of the --like file belongs to the head.
KPFCNN_PREFIXES = ("encoder_blocks.", "decoder_blocks.", "head_mlp.", "head_softmax.")
COUNTER_SUFFIX = "num_batches_tracked"


def network(name):
    """Which of the two networks a name belongs to."""
    return "KP-FCNN" if name.startswith(KPFCNN_PREFIXES) else "head"


def read_header(path):
    """The tensor table {name: (dtype, shape)} and metadata of a safetensors file."""
    with open(path, "rb") as f:
        size = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(size))
    meta = header.pop("__metadata__", {}) or {}
    return {n: (v["dtype"], list(v["shape"])) for n, v in header.items()}, meta


def load_state_dict(path):
    """The model_state_dict of a torch checkpoint (or the file itself if it is a state_dict)."""
    try:
        import torch
    except ImportError:
        sys.exit("this converter needs PyTorch (and NumPy): pip install torch numpy")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except TypeError:
        sys.exit(f"PyTorch {torch.__version__} has no weights_only loading: use PyTorch 1.13 or newer")
    if isinstance(obj, dict) and "model_state_dict" in obj:
        return obj["model_state_dict"], obj.get("epoch")
    if isinstance(obj, dict) and all(torch.is_tensor(v) for v in obj.values()):
        return obj, None
    sys.exit(f"{path}: no 'model_state_dict' in this checkpoint (keys: {sorted(obj)[:10]})")


def to_numpy(t):
    """A tensor (or array) as a contiguous NumPy array."""
    if hasattr(t, "detach"):
        t = t.detach().cpu()
        return t.numpy()
    return t


def check(state, expected, source):
    """Refuses, with every offending name, a state_dict that does not fit --like."""
    # Networks are judged from the known names only: an unknown name says nothing about them.
    present = {network(n) for n in state if n in expected}
    unknown = sorted(n for n in state if n not in expected)
    missing = [
        n
        for n in expected
        if network(n) in present and n not in state and not n.endswith(COUNTER_SUFFIX)
    ]
    wrong = [
        f"{n} is {list(state[n].shape)} in the checkpoint, {expected[n][1]} in the model"
        for n in state
        if n in expected and not n.endswith(COUNTER_SUFFIX) and list(state[n].shape) != expected[n][1]
    ]
    if unknown or missing or wrong:
        lines = [f"{source}: the checkpoint does not fit the model of --like"]
        for what, items in (("unknown", unknown), ("missing", missing), ("wrong shape", wrong)):
            if items:
                lines.append(f"  {what} ({len(items)}): " + ", ".join(items))
        if any(n.startswith("module.") for n in unknown):
            lines.append("  (names start with 'module.': strip the DataParallel prefix first)")
        sys.exit("\n".join(lines))
    if not present:
        sys.exit(f"{source}: the checkpoint holds no tensor at all")
    return sorted(present)


def arrays(state):
    """(name, dtype, shape, bytes) for each tensor: counters as int64, the rest as float32.
    int64 entries come first so that every tensor starts 8-byte aligned."""
    import numpy as np

    out = []
    for name, t in state.items():
        a = to_numpy(t)
        if name.endswith(COUNTER_SUFFIX):
            out.append((0, name, "I64", list(a.shape), np.ascontiguousarray(a, dtype="<i8").tobytes()))
        else:
            out.append((1, name, "F32", list(a.shape), np.ascontiguousarray(a, dtype="<f4").tobytes()))
    out.sort(key=lambda e: e[0])
    return [e[1:] for e in out]


def write_safetensors(path, tensors, metadata):
    """Writes a safetensors file atomically (temporary beside it, then os.replace)."""
    header = {"__metadata__": metadata}
    offset = 0
    for name, dtype, shape, data in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(data)]}
        offset += len(data)
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(blob)))
            f.write(blob)
            for _, _, _, data in tensors:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def convert(state, like, out, source, epoch=None, limits=None):
    """Checks `state` (name -> tensor or array) against the --like file and writes `out`."""
    expected, like_meta = read_header(like)
    nets = check(state, expected, source)
    meta = {"aegis.source": os.path.basename(source)}
    if "aegis.preset" in like_meta:
        meta["aegis.preset"] = like_meta["aegis.preset"]
    if "head" in nets and "aegis.attention" in like_meta:
        meta["aegis.attention"] = like_meta["aegis.attention"]
    if epoch is not None:
        meta["aegis.source_epoch"] = str(epoch)
    if limits:
        parts = limits.split(",")
        if len(parts) != 5 or not all(p.strip().isdigit() for p in parts):
            sys.exit(f"--limits {limits!r}: give five comma-separated counts, one per level")
        meta["aegis.limits"] = ",".join(p.strip() for p in parts)
    tensors = arrays(state)
    write_safetensors(out, tensors, meta)
    return nets, len(tensors)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="torch checkpoint (.tar) holding model_state_dict")
    p.add_argument("out", help="output weights file (.safetensors)")
    p.add_argument("--like", required=True, help="a weights file from `aegis init` with the expected names and shapes")
    p.add_argument("--limits", help="neighbour limits a,b,c,d,e to record in the metadata")
    args = p.parse_args(argv)
    state, epoch = load_state_dict(args.checkpoint)
    nets, count = convert(state, args.like, args.out, args.checkpoint, epoch, args.limits)
    print(f"wrote {args.out}: {count} tensors of the {' and '.join(nets)} from {args.checkpoint}")


if __name__ == "__main__":
    main()
