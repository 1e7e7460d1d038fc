"""What every BasisStore must do, written once and run against each real store.

A test module subclasses :class:`StoreContract` and provides three fixtures:
``make_store(retention=...)`` (a fresh, empty store; ``make_store.reopen(store)``
another instance of the same store, ``make_store.url_of(store)`` its URL for
another process, ``make_store.damage_pointer(store, ler_id)`` garbles its
current pointer), ``read_raw(store, ler_id,
version)`` and ``write_raw(store, ler_id, version, data)`` (the record's bytes as
stored, to damage them). No fakes: the stores are the real file system and the
real Redis server.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from precoder.store import BasisNotFound, BuildStatus, CorruptRecord, StoreLocked, codec

ROOT = Path(__file__).resolve().parents[1]
ARRAY_NAMES = ("elements_wl", "points_wl", "B", "S", "singular_values")


def small_basis(n: int = 24, distance: float = 40.0, side: float = 16.0) -> LerBasis:
    """Return the basis of a small LER (fast to build), distinct for distinct arguments."""
    elements = ArrayGeometry.ula(n, 0.5, "y").positions_wl
    points = Rectangle(distance, distance + side, -side / 2, side / 2).sample(1.0)
    return build_basis(elements, points)


def assert_same_bits(got: LerBasis, want: LerBasis) -> None:
    """Assert every array of ``got`` is ``want``'s bit for bit (dtype, shape, bytes)."""
    for name in ARRAY_NAMES:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype, name
        assert a.shape == b.shape, name
        assert a.tobytes(order="A") == b.tobytes(order="A"), name
    assert got.B.flags.f_contiguous
    assert got.S.strides[1] == got.S.itemsize  # rows contiguous (a view of the padded blocks)
    assert got.residual == want.residual
    assert got.sigma_rel_threshold == want.sigma_rel_threshold
    assert got.fingerprint == want.fingerprint
    assert got.method == want.method


def rewrite_header(record: bytes, mutate) -> bytes:
    """Return ``record`` with its header JSON changed by ``mutate(header)``, checksums fixed.

    The result passes the header CRC and payload SHA-256 checks, so only the
    format's own consistency checks can refuse it.
    """
    length = codec.header_length(record)
    header = json.loads(record[codec.PREFIX_BYTES : length])
    payload_start = -(-length // codec.ALIGNMENT) * codec.ALIGNMENT
    payload = record[payload_start:]
    mutate(header)
    header_bytes = json.dumps(header).encode()
    prefix = struct.pack(
        "<8sIII4x", codec.MAGIC, codec.FORMAT_VERSION, len(header_bytes), zlib.crc32(header_bytes)
    )
    head = prefix + header_bytes
    pad = bytes(-(-len(head) // codec.ALIGNMENT) * codec.ALIGNMENT - len(head))
    return head + pad + payload


def hold_write_lock_in_subprocess(url: str, ler_id: str = "room-a") -> subprocess.Popen:
    """Return a process that holds ``ler_id``'s write lock of the store at ``url``.

    It holds it until a line is written to its stdin; it has the lock when this returns.
    """
    code = (
        "import sys; from precoder.store import open_store\n"
        f"with open_store({url!r}).write_lock({ler_id!r}):\n"
        "    print('held', flush=True); sys.stdin.readline()\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        text=True,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    assert holder.stdout.readline().strip() == "held"
    return holder


def _entry(header: dict, name: str) -> dict:
    return next(e for e in header["arrays"] if e["name"] == name)


class StoreContract:
    """The behaviour both stores share; subclasses supply the fixtures named above."""

    def test_round_trip_is_bit_for_bit(self, make_store):
        store = make_store()
        basis = small_basis()
        info = store.put("room-a", basis, {"access_point": "ap-wall", "build_seconds": 0.5})
        stored = store.get("room-a")
        assert_same_bits(stored.basis, basis)
        assert stored.info == info
        assert info.rank == basis.rank
        assert (info.n_elements, info.n_samples) == (basis.n_elements, basis.n_samples)
        assert info.fingerprint == basis.fingerprint
        assert info.metadata["access_point"] == "ap-wall"
        assert info.metadata["build_seconds"] == 0.5
        assert info.metadata["method"] == "randomized"
        assert info.metadata["sigma_rel_threshold"] == basis.sigma_rel_threshold
        assert store.current("room-a") == info
        assert store.ler_ids() == ["room-a"]

    def test_empty_store_has_nothing(self, make_store):
        store = make_store()
        store.ping()
        assert store.current("room-a") is None
        assert store.versions("room-a") == []
        assert store.ler_ids() == []
        with pytest.raises(BasisNotFound, match="room-a"):
            store.get("room-a")
        assert store.current("../etc") is None
        with pytest.raises(BasisNotFound):
            store.get("../etc")

    def test_new_version_becomes_current_and_old_stays_readable(self, make_store):
        store = make_store(retention=5)
        first, second = small_basis(), small_basis(distance=50.0)
        v1 = store.put("room-a", first)
        v2 = store.put("room-a", second)
        assert v1.version < v2.version
        assert store.current("room-a") == v2
        assert_same_bits(store.get("room-a").basis, second)
        assert_same_bits(store.get("room-a", v1.version).basis, first)
        assert [v.version for v in store.versions("room-a")] == [v1.version, v2.version]
        with pytest.raises(BasisNotFound):
            store.get("room-a", "20000101T000000.000000Z-00000000")
        other = store.put("room-b", first)
        assert store.ler_ids() == ["room-a", "room-b"]
        assert store.current("room-a") == v2
        assert store.current("room-b") == other

    def test_retention_deletes_the_oldest_versions(self, make_store, read_raw):
        store = make_store(retention=2)
        infos = [store.put("room-a", small_basis(distance=40.0 + i)) for i in range(4)]
        kept = [v.version for v in store.versions("room-a")]
        assert kept == [infos[2].version, infos[3].version]
        for old in infos[:2]:
            with pytest.raises(BasisNotFound):
                store.get("room-a", old.version)
            assert read_raw(store, "room-a", old.version) is None  # deleted, not just hidden
        assert store.current("room-a") == infos[3]
        assert_same_bits(store.get("room-a", infos[2].version).basis, small_basis(distance=42.0))

    def test_concurrent_readers_never_see_a_partial_or_mixed_record(self, make_store):
        store = make_store(retention=1)
        bases = [small_basis(n=32), small_basis(n=32, distance=55.0)]
        by_fingerprint = {b.fingerprint: b for b in bases}
        store.put("room-a", bases[0])
        stop = threading.Event()
        seen: list[str] = []
        failures: list[BaseException] = []

        def reader() -> None:
            while not stop.is_set():
                try:
                    stored = store.get("room-a")
                    assert_same_bits(stored.basis, by_fingerprint[stored.info.fingerprint])
                    seen.append(stored.info.version)
                except BaseException as exc:  # reported in the main thread
                    failures.append(exc)
                    return

        threads = [threading.Thread(target=reader) for _ in range(3)]
        for thread in threads:
            thread.start()
        written = [store.put("room-a", bases[i % 2]).version for i in range(1, 25)]
        stop.set()
        for thread in threads:
            thread.join()
        assert not failures, failures[0]
        assert len(set(seen) & set(written)) >= 2  # the readers did overlap the writes

    def test_flipped_payload_byte_is_refused(self, make_store, read_raw, write_raw):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = bytearray(read_raw(store, "room-a", info.version))
        raw[-100] ^= 0x01
        write_raw(store, "room-a", info.version, bytes(raw))
        with pytest.raises(CorruptRecord, match="payload checksum"):
            store.get("room-a")

    def test_flipped_header_byte_is_refused(self, make_store, read_raw, write_raw):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = bytearray(read_raw(store, "room-a", info.version))
        raw[codec.PREFIX_BYTES + 10] ^= 0x20
        write_raw(store, "room-a", info.version, bytes(raw))
        with pytest.raises(CorruptRecord, match="header checksum"):
            store.get("room-a", info.version)

    @pytest.mark.parametrize("keep", [0, 10, codec.PREFIX_BYTES + 5, -1, -4096])
    def test_truncated_record_is_refused(self, make_store, read_raw, write_raw, keep):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = read_raw(store, "room-a", info.version)
        write_raw(store, "room-a", info.version, raw[:keep])
        with pytest.raises(CorruptRecord, match="truncated"):
            store.get("room-a")

    def test_extra_bytes_are_refused(self, make_store, read_raw, write_raw):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = read_raw(store, "room-a", info.version)
        write_raw(store, "room-a", info.version, raw + b"\0")
        with pytest.raises(CorruptRecord, match="longer than its header says"):
            store.get("room-a")

    @pytest.mark.parametrize(
        ("mutate", "message"),
        [
            (lambda h: _entry(h, "S").update(dtype="<c8"), "S has dtype '<c8', expected '<c16'"),
            (lambda h: _entry(h, "B").update(dtype=">c16"), "B has dtype '>c16'"),
            (lambda h: _entry(h, "B").update(order="C"), "B has order 'C'"),
            (lambda h: h.update(rank=h["rank"] + 1), "inconsistent with r="),
            (lambda h: h["arrays"].pop(), "arrays"),
            (lambda h: h.update(format="zip"), "does not describe an LER basis"),
            (lambda h: h.pop("fingerprint"), "fingerprint"),
        ],
    )
    def test_inconsistent_header_is_refused(self, make_store, read_raw, write_raw, mutate, message):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = read_raw(store, "room-a", info.version)
        write_raw(store, "room-a", info.version, rewrite_header(raw, mutate))
        with pytest.raises(CorruptRecord, match=message.replace("(", r"\(")):
            store.get("room-a")

    def test_record_of_another_format_version_is_refused(self, make_store, read_raw, write_raw):
        store = make_store()
        info = store.put("room-a", small_basis())
        raw = bytearray(read_raw(store, "room-a", info.version))
        raw[8:12] = struct.pack("<I", codec.FORMAT_VERSION + 1)
        write_raw(store, "room-a", info.version, bytes(raw))
        with pytest.raises(CorruptRecord, match="format version"):
            store.get("room-a")

    def test_damaged_old_version_does_not_affect_the_current_one(
        self, make_store, read_raw, write_raw
    ):
        store = make_store()
        old = store.put("room-a", small_basis())
        new = store.put("room-a", small_basis(distance=45.0))
        write_raw(store, "room-a", old.version, b"garbage")
        assert store.get("room-a").info == new
        with pytest.raises(CorruptRecord):
            store.get("room-a", old.version)

    def test_damaged_pointer_is_refused_then_repaired_by_the_next_write(self, make_store):
        store = make_store()
        store.put("room-a", small_basis())
        make_store.damage_pointer(store, "room-a")
        with pytest.raises(CorruptRecord, match="not valid JSON"):
            store.current("room-a")
        with pytest.raises(CorruptRecord):
            store.get("room-a")
        repaired = store.put("room-a", small_basis(distance=45.0))
        assert store.current("room-a") == repaired
        assert_same_bits(store.get("room-a").basis, small_basis(distance=45.0))

    def test_write_lock_is_exclusive(self, make_store):
        store = make_store()
        other = make_store.reopen(store)
        with store.write_lock("room-a"):
            with pytest.raises(StoreLocked, match="room-a"), other.write_lock("room-a", 0.2):
                pass
            with other.write_lock("room-b"):
                pass
        with other.write_lock("room-a"):
            pass

    def test_write_lock_excludes_another_process(self, make_store):
        store = make_store()
        holder = hold_write_lock_in_subprocess(make_store.url_of(store))
        try:
            locked = pytest.raises(StoreLocked, match=rf"pid {holder.pid} on")
            with locked, store.write_lock("room-a"):
                pass
        finally:
            holder.communicate("\n", timeout=10)
        with store.write_lock("room-a"):
            pass

    def test_write_lock_of_a_killed_holder_is_free_at_once(self, make_store):
        store = make_store()
        holder = hold_write_lock_in_subprocess(make_store.url_of(store))
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=10)
        with store.write_lock("room-a", timeout_s=0.0):
            store.put("room-a", small_basis())
        assert store.current("room-a") is not None

    def test_watch_reports_new_versions(self, make_store):
        store = make_store()
        first = store.put("room-a", small_basis())
        events = store.watch(poll_interval_s=0.05)
        assert next(events) == ("room-a", first.version)
        second = store.put("room-a", small_basis(distance=45.0))
        assert next(events) == ("room-a", second.version)
        other = store.put("room-b", small_basis())
        assert next(events) == ("room-b", other.version)
        events.close()

    def test_bad_ler_id_is_refused_on_write(self, make_store):
        store = make_store()
        with pytest.raises(ValueError, match="invalid LER id"):
            store.put("../escape", small_basis())

    def test_arrays_read_back_are_read_only(self, make_store):
        store = make_store()
        store.put("room-a", small_basis())
        basis = store.get("room-a").basis
        for name in ARRAY_NAMES:
            assert not getattr(basis, name).flags.writeable, name
        assert np.isfinite(basis.S).all()

    # -- runtime LERs ----------------------------------------------------------------------

    def test_runtime_definitions_round_trip_and_replace(self, make_store):
        store = make_store()
        assert store.definitions() == {}
        definition = {"access_point": "ap-wall", "sampling_step": 5.0, "threshold_db": -80.0}
        store.put_definition("ward-1", definition, "f" * 64)
        got = store.definitions()
        assert list(got) == ["ward-1"]
        assert got["ward-1"].definition == definition
        assert got["ward-1"].fingerprint == "f" * 64
        assert got["ward-1"].updated_at.endswith("Z")
        store.put_definition("ward-1", {**definition, "threshold_db": -90.0}, "e" * 64)
        store.put_definition("ward-2", definition, "d" * 64)
        again = make_store.reopen(store).definitions()
        assert sorted(again) == ["ward-1", "ward-2"]
        assert again["ward-1"].definition["threshold_db"] == -90.0
        assert again["ward-1"].fingerprint == "e" * 64
        assert store.ler_ids() == []  # a definition is not a basis
        with pytest.raises(ValueError, match="invalid LER id"):
            store.put_definition("../escape", definition, "f" * 64)

    def test_build_status_round_trip(self, make_store):
        store = make_store()
        assert store.build_status("ward-1") is None
        written = store.put_build_status(
            BuildStatus(
                "ward-1", "building", "f" * 64, progress=0.25, owner={"host": "h", "pid": 1}
            )
        )
        got = make_store.reopen(store).build_status("ward-1")
        assert got == written
        assert (got.state, got.progress, dict(got.owner)) == (
            "building",
            0.25,
            {"host": "h", "pid": 1},
        )
        assert got.updated_at.endswith("Z")
        store.put_build_status(BuildStatus("ward-1", "failed", "f" * 64, 1.0, "out of memory"))
        assert store.build_status("ward-1").reason == "out of memory"
        assert store.build_status("../etc") is None

    def test_a_conditional_build_status_is_written_only_while_so_defined(self, make_store):
        store = make_store()
        status = BuildStatus("ward-1", "building", "f" * 64, 0.5)
        assert store.put_build_status(status, if_defined_as="f" * 64) is None  # not defined
        assert store.build_status("ward-1") is None
        store.put_definition("ward-1", {"access_point": "ap-wall"}, "f" * 64)
        written = store.put_build_status(status, if_defined_as="f" * 64)
        assert written is not None
        assert make_store.reopen(store).build_status("ward-1") == written
        later = BuildStatus("ward-1", "building", "f" * 64, 0.9)
        assert store.put_build_status(later, if_defined_as="e" * 64) is None  # redefined
        assert store.build_status("ward-1").progress == 0.5
        store.delete_ler("ward-1")
        assert store.put_build_status(later, if_defined_as="f" * 64) is None  # deleted
        assert store.build_status("ward-1") is None

    def test_a_delete_racing_conditional_status_writes_leaves_no_status(self, make_store):
        # A build rewrites its status in a loop while its LER is deleted: each write is
        # atomic with the delete (before it, and removed by it, or after it, and refused).
        store = make_store()
        status = BuildStatus("ward-1", "building", "f" * 64, 0.5)
        for _ in range(10):
            store.put_definition("ward-1", {"access_point": "ap-wall"}, "f" * 64)
            stop = threading.Event()
            written = []

            def build(stop=stop, written=written) -> None:
                while not stop.is_set():
                    written.append(store.put_build_status(status, if_defined_as="f" * 64))

            writer = threading.Thread(target=build)
            writer.start()
            while not written:
                time.sleep(0.001)
            store.delete_ler("ward-1")
            stop.set()
            writer.join(timeout=30)
            assert written[0] is not None  # it wrote while defined
            assert store.build_status("ward-1") is None

    def test_delete_ler_removes_definition_status_versions_and_pointer(self, make_store):
        store = make_store(retention=5)
        store.put_definition("ward-1", {"access_point": "ap-wall"}, "f" * 64)
        store.put_build_status(BuildStatus("ward-1", "ready", "f" * 64, 1.0))
        for distance in (40.0, 45.0):
            store.put("ward-1", small_basis(distance=distance))
        kept = store.put("room-a", small_basis())
        assert store.delete_ler("ward-1") is True
        for view in (store, make_store.reopen(store)):
            assert view.definitions() == {}
            assert view.build_status("ward-1") is None
            assert view.current("ward-1") is None
            assert view.versions("ward-1") == []
            assert view.ler_ids() == ["room-a"]
            with pytest.raises(BasisNotFound):
                view.get("ward-1")
        assert store.current("room-a") == kept
        assert store.delete_ler("ward-1") is False
        store.put("ward-1", small_basis())  # the id can be used again
        assert store.ler_ids() == ["room-a", "ward-1"]
