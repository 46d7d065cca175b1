"""hlps_jax.logs.RunLog: a resumed run repeats no step, in the CSV or in TensorBoard."""

import csv
import struct

from tensorboardX.proto import event_pb2

from hlps_jax.logs import RunLog


def _row(step, q):
    return {"env_steps": step, "seed": 0, "q": q}


def _events(path):
    """Every event of one TensorBoard file (TFRecord: length, crc, payload, crc)."""
    data, i, out = path.read_bytes(), 0, []
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        event = event_pb2.Event()
        event.ParseFromString(data[i + 12 : i + 12 + n])
        out.append(event)
        i += 16 + n
    return out


def test_a_resumed_log_drops_later_rows_and_purges_them_in_tensorboard(tmp_path):
    log = RunLog(tmp_path)
    log.write([_row(100, 1.0), _row(200, 2.0), _row(300, 3.0)])
    log.close()
    first = set((tmp_path / "tb").iterdir())
    log = RunLog(tmp_path, resume_env_steps=100)
    log.write([_row(200, 20.0)])
    log.close()
    with open(tmp_path / "metrics.csv") as f:
        rows = [(int(r["env_steps"]), float(r["q"])) for r in csv.DictReader(f)]
    assert rows == [(100, 1.0), (200, 20.0)]
    (resumed,) = set((tmp_path / "tb").iterdir()) - first
    events = _events(resumed)
    # TensorBoard drops earlier files' points at steps ≥ a SessionLog START's step.
    starts = [e.step for e in events if e.HasField("session_log") and e.session_log.status == 1]
    assert starts == [101]
    assert [
        (e.step, v.simple_value) for e in events for v in e.summary.value if v.tag == "seed0/q"
    ] == [(200, 20.0)]
    # A fresh run has no purge.
    (fresh,) = first
    assert not any(e.HasField("session_log") for e in _events(fresh))
