"""What XLA's persistent compilation cache keyed each program on, and which part of the key
differs between two commands: the tool for "the carried ``.jaxcache`` missed" (0s′, the
thirty-second session: all three programs compiled again on another H100 host).

    python -m experiments.cache_keys run --log keys.jsonl -- hlps_jax.train --task antmaze ...
    python -m experiments.cache_keys compare A/cache_keys.jsonl B/cache_keys.jsonl

``run`` runs a module (``python -m MODULE ARGS``) with every cache key jax computes written to
``--log``, one JSON line per program: ``{"key": "jit__interval_full-<hash>", "parts":
{"computation": <hash>, "jax_lib version": …, "backend version": …, "XLA flags": …,
"compile_options": …, "accelerator_config": …, …}}``, each part's own SHA-256 as jax's
``cache_key`` module logs it at DEBUG. Each line also has ``"accelerator": {"sha256", "text"}``:
the SHA-256 of what the ``accelerator_config`` part hashes (the devices' serialized topology
in the pinned jax 0.9.2; in newer jax, the device image's 0.11.2, its 8-byte
``fingerprint``, then logged as ``"fingerprint"`` too: the thirty-sixth session found the
earlier log's SHA-256 moving between processes of one H100, where jax's part did not), and
the serialized topology's printable strings (on a GPU the card's memory, clocks, CUDA,
driver and the host CPU's LLVM target; on the CPU the target and its features). ``compare``
matches the programs of two logs by name (in order, for a name compiled more than once) and prints,
per program, the key's parts that differ (a Markdown table); programs only one log has are
named. Where ``accelerator_config`` differs, it prints the topology strings that only one
log has (the thirty-fifth session: a carried cache missed on a new machine start of the
same card type on that part alone).

``run --portable-gpu-key`` also keys GPU programs by the cards' kind, compute capability,
core count and number, the platform version and the CUDA driver's and cuDNN's versions
instead of the host's topology fingerprint (:func:`use_portable_gpu_key`): two H100 hosts
with the same ``nvidia-smi`` line (card, memory, driver) had different fingerprints (the
thirty-fifth session's miss), so a cache carried from one missed on the other. It no longer
covers the cards' clocks and the host CPU's target (:func:`portable_text`). Opt-in
(``run_learning.sh``'s ``PORTABLE_CACHE=1``), measured on one H100 host only: a resumed
command there loaded every program in 36.3 s, as the standard keys' cached resumes do, and
trained at the usual rate (thirty-seventh session), and a session later a fresh machine
start of the same kind loaded the interval program written there (thirty-eighth); where
two hosts' fingerprints differ, a hit is not yet measured.

It reads jax's private ``jax._src.cache_key`` (its ``get`` and its debug lines). Where a jax
version lacks them, ``run`` says so on stderr and runs the module unrecorded: a diagnostic
never costs a learning run.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import logging
import re
import runpy
import sys
import threading
from pathlib import Path

PREFIX = "get_cache_key hash of serialized "


class CacheKeyError(ValueError):
    """Bad input: the message says what was wrong and what is allowed."""


class _Parts(logging.Handler):
    """Collects each key's part hashes from jax's debug lines, per thread (the trainer
    compiles its programs in parallel threads, each computing its own key); passes every
    record above DEBUG on to the loggers above, as if it had propagated."""

    def __init__(self, parent: logging.Logger | None):
        super().__init__(logging.DEBUG)
        self.parent = parent
        self.parts: dict[int, dict[str, str]] = {}

    def emit(self, record):
        message = record.getMessage()
        if message.startswith(PREFIX):
            name, _, digest = message.removeprefix(PREFIX).rpartition(": ")
            self.parts.setdefault(record.thread, {})[name] = digest
        elif record.levelno > logging.DEBUG and self.parent is not None:
            self.parent.handle(record)


def hashes_fingerprint() -> bool:
    """Whether this jax's ``accelerator_config`` key part hashes the topology's 8-byte
    ``fingerprint()`` rather than its ``serialize()`` bytes (the pinned jax 0.9.2 hashes the
    bytes; the device image's 0.11.2, by its logs, the fingerprint): read from the hashing
    function's own source."""
    try:
        from jax._src import cache_key

        # jax's own function, also under use_portable_gpu_key (getsource follows the
        # wrapper's __wrapped__; unwrap says so)
        own = inspect.unwrap(cache_key._hash_accelerator_config)
        return "fingerprint()" in inspect.getsource(own)
    except (ImportError, AttributeError, OSError, TypeError):
        return False


def topology(devices) -> dict | None:
    """``{"sha256": <hex>, "text": [str, ...]}`` of the devices' topology, or ``None`` where
    this backend cannot give one (jax then hashes the devices themselves). ``sha256`` is of
    the bytes jax's ``accelerator_config`` key part hashes: the serialized topology (jax
    0.9.2), or its ``fingerprint`` (newer jax, the device's 0.11.2; then in the entry too);
    ``text`` is the serialized topology's printable runs of 4 or more characters, in order.
    On an H100 the serialized bytes differ between processes of one machine (the
    thirty-sixth session: three SHA-256s for one set of strings) while jax's part stays put."""
    try:
        import numpy as np
        from jax._src.lib import xla_client

        topo = xla_client.get_topology_for_devices(list(np.asarray(devices).flat))
    except Exception:  # noqa: BLE001 - a diagnostic: no topology, no entry
        return None
    try:
        raw = topo.serialize()
    except Exception:  # noqa: BLE001 - a fingerprint may still be had
        raw = None
    text = [] if raw is None else [r.decode("ascii") for r in re.findall(rb"[ -~]{4,}", raw)]
    if hashes_fingerprint():
        try:
            fingerprint = int(topo.fingerprint())
        except Exception:  # noqa: BLE001 - what jax then hashes instead is not known here
            return None
        digest = hashlib.sha256(fingerprint.to_bytes(8, byteorder="big")).hexdigest()
        return {"sha256": digest, "fingerprint": fingerprint, "text": text}
    if raw is None:
        return None
    return {"sha256": hashlib.sha256(raw).hexdigest(), "text": text}


def devices_argument(get, args: tuple, kwargs: dict):
    """The ``devices`` argument of a call ``get(*args, **kwargs)`` by ``get``'s own signature
    (jax 0.9's ``cache_key.get(module, devices, compile_options, backend, …)``), or ``None``
    where it has none or the call does not bind."""
    try:
        return inspect.signature(get).bind(*args, **kwargs).arguments.get("devices")
    except (TypeError, ValueError):  # no signature, or arguments it does not take
        return None


PORTABLE_TAG = "hlps-jax portable GPU key v1"


def portable_text(devices) -> str | None:
    """What the portable key hashes in place of the topology for ``devices`` (all GPUs):
    their number, each one's kind, compute capability and core count, the client's platform
    version, and the CUDA driver's and cuDNN's versions where jax can read them; ``None``
    where any device is not a GPU (its key stays jax's own). jax 0.11.2 hashes the
    topology's fingerprint, which differed between two H100 hosts whose ``nvidia-smi`` line
    was the same (card, 81 559 MiB, driver 580.178.04; the thirty-fifth and thirty-sixth
    sessions), so a cache carried from one missed on the other. What the portable key no
    longer covers: the cards' clocks and exact memory size and the host CPU's LLVM target,
    which are in the topology; a program compiled for one host may be tuned for its
    clocks, and XLA's autotuning results travel with the cache. Measured on H100s of one
    fingerprint (it hit, also across a machine start); across fingerprints not yet."""
    import numpy as np

    devs = list(np.asarray(devices).flat)
    if not devs or any(getattr(d, "platform", None) != "gpu" for d in devs):
        return None
    each = [
        f"{d.device_kind}|{getattr(d, 'compute_capability', '')}|{getattr(d, 'core_count', '')}"
        for d in devs
    ]
    versions = []
    try:
        versions.append(str(devs[0].client.platform_version))
    except Exception:  # noqa: BLE001 - a client without one: the other parts still key it
        versions.append("")
    try:
        from jax._src.lib import cuda_versions

        versions.append(f"driver {cuda_versions.cuda_driver_get_version()}")
        versions.append(f"cudnn {cuda_versions.cudnn_get_version()}")
    except Exception:  # noqa: BLE001 - no CUDA plugin (a stand-in device, ROCm)
        pass
    return f"{PORTABLE_TAG};{len(devs)};{';'.join(each)};{';'.join(versions)}"


def use_portable_gpu_key() -> bool:
    """From now on, key GPU programs in XLA's persistent cache by :func:`portable_text`
    instead of the topology's fingerprint, so that a ``.jaxcache`` carried to another host of
    the same card type can hit (measured on one fingerprint only); every other part of the key (the
    computation, compile options, XLA flags, jax and backend versions) and every CPU
    program's key stay jax's own.
    ``False`` (and a note on stderr) where this jax has no ``_hash_accelerator_config``."""
    try:
        from jax._src import cache_key
    except ImportError as err:
        print(f"cache_keys: no portable key, this jax has no cache_key ({err})", file=sys.stderr)
        return False
    original = getattr(cache_key, "_hash_accelerator_config", None)
    if original is None:
        print("cache_keys: no portable key, this jax's cache_key has no "
              "_hash_accelerator_config", file=sys.stderr)  # fmt: skip
        return False

    def hash_accelerator_config(hash_obj, accelerators, *args, **kwargs):
        try:
            text = portable_text(accelerators)
        except Exception:  # noqa: BLE001 - never cost a compile: jax's own key then
            text = None
        if text is None:
            return original(hash_obj, accelerators, *args, **kwargs)
        hash_obj.update(text.encode("utf-8"))

    hash_accelerator_config.__wrapped__ = original  # what jax itself would hash
    cache_key._hash_accelerator_config = hash_accelerator_config
    return True


def record(path: str | Path, portable: bool = False) -> bool:
    """From now on, append every cache key jax computes in this process to ``path`` (JSON
    lines); ``False`` (and a note on stderr) where this jax has no ``cache_key.get``. With
    ``portable`` (:func:`use_portable_gpu_key` in force) a GPU program's line also has
    ``"portable"``, the text its accelerator part hashed."""
    try:
        from jax._src import cache_key
    except ImportError as err:
        print(
            f"cache_keys: not recorded, this jax has no cache_key module ({err})", file=sys.stderr
        )
        return False
    original = getattr(cache_key, "get", None)
    if original is None or not hasattr(cache_key, "logger"):
        print("cache_keys: not recorded, this jax's cache_key has no get/logger", file=sys.stderr)
        return False
    logger = cache_key.logger
    handler = _Parts(logger.parent)
    logger.addHandler(handler)
    # DEBUG makes jax hash each part a second time, for its log line (the computation's
    # bytecode included: a fraction of a second per program next to its compile).
    logger.setLevel(logging.DEBUG)
    logger.propagate = False  # the parts go to the file, the rest up through the handler
    out = Path(path)
    lock = threading.Lock()
    topologies: dict[tuple, dict | None] = {}  # per set of devices: it costs a serialization
    warned = []  # a call without devices is said once on stderr

    def get(*args, **kwargs):
        me = threading.get_ident()
        handler.parts[me] = {}
        try:
            key = original(*args, **kwargs)
        finally:
            parts = handler.parts.pop(me, {})
        entry = {"key": key, "parts": parts}
        devices = devices_argument(original, args, kwargs)
        if devices is None and not warned:
            warned.append(True)
            print("cache_keys: this jax's cache_key.get has no devices argument; the "
                  "topology is not logged", file=sys.stderr)  # fmt: skip
        if devices is not None:
            try:
                import numpy as np

                # CPU device 0 and CUDA device 0 share an id: the platform tells them apart
                ids = tuple((d.platform, int(d.id)) for d in np.asarray(devices).flat)
            except Exception:  # noqa: BLE001 - not an array of devices: leave it out
                ids = None
            if ids is not None:
                if ids not in topologies:
                    topologies[ids] = topology(devices)
                if topologies[ids] is not None:
                    entry["accelerator"] = topologies[ids]
            text = portable_text(devices) if portable else None
            # only where the key's part is that text's hash: the patch really applied
            digest = text and hashlib.sha256(text.encode("utf-8")).hexdigest()
            if digest and parts.get("accelerator_config") == digest:
                entry["portable"] = text
        with lock, open(out, "a") as f:
            f.write(json.dumps(entry) + "\n")
        return key

    cache_key.get = get
    return True


def read(path: str | Path) -> list[dict]:
    """The programs of a ``run`` log, in compile order."""
    path = Path(path)
    if not path.is_file():
        raise CacheKeyError(f"{path}: no such file (a cache_keys.jsonl written by `run`)")
    programs = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            if not (isinstance(entry["key"], str) and isinstance(entry["parts"], dict)):
                raise TypeError("key must be a string and parts an object")
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise CacheKeyError(
                f"{path}:{i}: not a cache-key line ({err}); each line is "
                '{"key": "<program>-<hash>", "parts": {<part>: <hash>}}'
            ) from err
        programs.append(entry)
    return programs


def program_name(key: str) -> str:
    """``jit__interval_full`` of ``jit__interval_full-<hash>``."""
    return key.rpartition("-")[0] or key


def compare(a: list[dict], b: list[dict]) -> list[dict]:
    """Per program (matched by name, in order): ``{"program", "same", "differs"}`` with the
    parts that differ (``differs`` empty: the same key) or ``{"program", "only": "A"|"B"}``."""

    def by_name(programs):
        out: dict[str, list[dict]] = {}
        for p in programs:
            out.setdefault(program_name(p["key"]), []).append(p)
        return out

    left, right = by_name(a), by_name(b)
    rows = []
    for name in dict.fromkeys([*left, *right]):
        xs, ys = left.get(name, []), right.get(name, [])
        for i in range(max(len(xs), len(ys))):
            label = name if max(len(xs), len(ys)) == 1 else f"{name} #{i + 1}"
            if i >= len(xs) or i >= len(ys):
                rows.append({"program": label, "only": "A" if i < len(xs) else "B"})
                continue
            pa, pb = xs[i]["parts"], ys[i]["parts"]
            parts = list(dict.fromkeys([*pa, *pb]))
            row = {
                "program": label,
                "same": xs[i]["key"] == ys[i]["key"],
                "differs": [p for p in parts if pa.get(p) != pb.get(p)],
            }
            ta, tb = xs[i].get("accelerator"), ys[i].get("accelerator")
            if "accelerator_config" in row["differs"] and ta and tb:
                row["accelerator"] = {
                    "only_a": [t for t in ta["text"] if t not in tb["text"]],
                    "only_b": [t for t in tb["text"] if t not in ta["text"]],
                }
            rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| program | key | parts that differ |", "| --- | --- | --- |"]
    for r in rows:
        if "only" in r:
            lines.append(f"| {r['program']} | only in {r['only']} | – |")
        else:
            same = "same" if r["same"] else "differs"
            lines.append(f"| {r['program']} | {same} | {', '.join(r['differs']) or '–'} |")
    seen = []  # each distinct topology difference once, after the table
    for r in rows:
        diff = r.get("accelerator")
        if diff is None or diff in seen:
            continue
        seen.append(diff)
        lines.append("")
        lines.append(f"accelerator_config, first differing in {r['program']}:")
        if not diff["only_a"] and not diff["only_b"]:
            lines.append("- the topology's strings are the same: a binary field differs")
        for side in ("a", "b"):
            for text in diff[f"only_{side}"]:
                lines.append(f"- only in {side.upper()}: `{text}`")
    return "\n".join(lines) + "\n"


def _check_run(module: str, log: Path) -> None:
    """``run``'s arguments: a module Python can import and a log in an existing folder."""
    import importlib.util

    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a missing parent package, an empty or relative name
        found = False
    if not found:
        raise CacheKeyError(
            f"module {module!r} not found; give one that `python -m MODULE` runs, "
            "e.g. hlps_jax.train"
        )
    if log.is_dir() or not log.parent.is_dir():
        raise CacheKeyError(
            f"--log {log}: a file to append to, in an existing folder (not a folder itself)"
        )


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run `python -m MODULE ARGS` recording its cache keys")
    run.add_argument("--log", required=True, type=Path, help="the JSON-lines file to append to")
    run.add_argument(
        "--portable-gpu-key",
        action="store_true",
        help="key GPU programs by card kind and count, not the host's topology fingerprint",
    )
    run.add_argument("module", help="the module to run, e.g. hlps_jax.train")
    run.add_argument("args", nargs=argparse.REMAINDER, help="its arguments (after --)")
    cmp = sub.add_parser("compare", help="which parts of two logs' keys differ")
    cmp.add_argument("a", type=Path)
    cmp.add_argument("b", type=Path)
    args = parser.parse_args(argv)
    if args.command == "run":
        module_args = args.args[1:] if args.args[:1] == ["--"] else args.args
        try:  # before the run: a bad log path would otherwise fail inside jax's compile
            _check_run(args.module, args.log)
        except CacheKeyError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        portable = args.portable_gpu_key and use_portable_gpu_key()
        record(args.log, portable=portable)
        sys.argv = [args.module, *module_args]
        try:
            runpy.run_module(args.module, run_name="__main__", alter_sys=True)
        except SystemExit as exit_:  # the module's own exit status is the command's
            code = exit_.code
            if code is None or isinstance(code, int):
                return code or 0
            print(code, file=sys.stderr)  # sys.exit("message"), as Python would print it
            return 1
        return 0
    try:
        rows = compare(read(args.a), read(args.b))
    except CacheKeyError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table(rows), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
