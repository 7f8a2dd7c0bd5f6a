"""Make PyPI's CUDA torchvision importable next to a CPU-only torch.

Run with the vLLM env's python (setup_env.sh does). Idempotent.

Why: the only torchvision 0.28.0 wheel reachable here is PyPI's CUDA build.
Its C++ extension (torchvision/_C.so) links libc10_cuda.so/libtorch_cuda.so,
which torch==2.13.0+cpu does not ship, so the extension silently fails to load
(torchvision.extension._has_ops() -> False). torchvision 0.28's
_meta_registrations.py then registers fake kernels for "torchvision::nms" and
"torchvision::qnms" unconditionally, and that raises at import time:

    RuntimeError: operator torchvision::nms does not exist

The patch guards those two registrations the same way the module already
guards all the others (register_meta checks _has_ops()). Result: torchvision
imports; transforms (used by the Qwen-VL fast image processor) work; the
custom C++ ops (nms, roi_align, ...) stay unavailable and raise torchvision's
own "Couldn't load custom C++ ops" if ever called. Nothing in the Qwen3-VL
text+image path calls them.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

EXPECTED_VERSION = "0.28.0"
MARKER = "# hypereyes-tests-vllm: guarded fake registrations"
OLD_DECORATOR = '@torch.library.register_fake("torchvision::'
NEW_DECORATOR = '@_hypereyes_register_fake_if_ops("torchvision::'
ANCHOR = "\n\n@functools.lru_cache(None)\ndef get_meta_lib():"
HELPER = f"""


{MARKER}
def _hypereyes_register_fake_if_ops(qualname):
    if torchvision.extension._has_ops():
        return torch.library.register_fake(qualname)
    return lambda fn: fn
"""


def main() -> int:
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        print("patch_torchvision: torchvision is not installed", file=sys.stderr)
        return 1
    pkg = pathlib.Path(spec.origin).parent
    version_file = pkg / "version.py"
    version_text = version_file.read_text() if version_file.exists() else ""
    if f"__version__ = '{EXPECTED_VERSION}" not in version_text and (
        f'__version__ = "{EXPECTED_VERSION}' not in version_text
    ):
        print(
            f"patch_torchvision: expected torchvision {EXPECTED_VERSION} in {pkg}; "
            "re-check the patch before bumping the pin",
            file=sys.stderr,
        )
        return 1
    target = pkg / "_meta_registrations.py"
    src = target.read_text()
    if MARKER in src:
        print(f"patch_torchvision: already patched ({target})")
        return 0
    n = src.count(OLD_DECORATOR)
    if n != 2 or ANCHOR not in src:
        print(
            f"patch_torchvision: unexpected contents of {target} "
            f"({n} unguarded register_fake decorators, anchor found: {ANCHOR in src})",
            file=sys.stderr,
        )
        return 1
    patched = src.replace(OLD_DECORATOR, NEW_DECORATOR).replace(ANCHOR, HELPER + ANCHOR, 1)
    target.write_text(patched)
    # Drop a stale bytecode cache so the next import compiles the patched file.
    for pyc in (pkg / "__pycache__").glob("_meta_registrations.*.pyc"):
        pyc.unlink()
    print(f"patch_torchvision: patched {target} (guarded {n} fake registrations)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
