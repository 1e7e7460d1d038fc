"""The embedded file store, against a real directory (tmp_path), plus open_store's URLs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from precoder.store import (
    BuildStatus,
    InvalidStoreUrl,
    StoreUnavailable,
    open_store,
)
from precoder.store.file import CURRENT_FILE, FileStore
from tests.store_contract import StoreContract, assert_same_bits, small_basis
from tests.tolerance import assert_close


class _Factory:
    def __init__(self, root):
        self.root = root
        self.count = 0

    def __call__(self, retention: int = 3) -> FileStore:
        self.count += 1
        return FileStore(self.root / f"store{self.count}", retention=retention)

    @staticmethod
    def reopen(store: FileStore) -> FileStore:
        return FileStore(store.root, retention=store.retention)

    @staticmethod
    def url_of(store: FileStore) -> str:
        return f"file://{store.root}?retention={store.retention}"

    @staticmethod
    def damage_pointer(store: FileStore, ler_id: str) -> None:
        (store.root / ler_id / CURRENT_FILE).write_bytes(b'{"ler_id": "room-a", "vers')


@pytest.fixture
def make_store(tmp_path):
    return _Factory(tmp_path)


@pytest.fixture
def read_raw():
    def read(store: FileStore, ler_id: str, version: str) -> bytes | None:
        try:
            return store.record_path(ler_id, version).read_bytes()
        except FileNotFoundError:
            return None

    return read


@pytest.fixture
def write_raw():
    def write(store: FileStore, ler_id: str, version: str, data: bytes) -> None:
        store.record_path(ler_id, version).write_bytes(data)

    return write


class TestFileStore(StoreContract):
    """The shared contract, on the file store."""


def test_layout_is_one_file_per_version_and_a_pointer(tmp_path):
    store = FileStore(tmp_path / "s", retention=2)
    infos = [store.put("room-a", small_basis()) for _ in range(3)]
    names = sorted(n for n in os.listdir(tmp_path / "s" / "room-a") if not n.startswith("."))
    assert names == sorted([CURRENT_FILE] + [f"{i.version}.lerb" for i in infos[1:]])
    assert infos[2].version in (tmp_path / "s" / "room-a" / CURRENT_FILE).read_text()


def test_leftover_temporary_file_of_a_dead_writer_is_ignored_then_removed(tmp_path):
    store = FileStore(tmp_path)
    first = store.put("room-a", small_basis())
    # What a writer killed mid-write leaves: a partial temporary file named after its pid.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    pid = int(dead.stdout)
    record = store.record_path("room-a", first.version)
    leftover = record.with_name(f".{record.name}.tmp-{os.uname().nodename}-{pid}")
    leftover.write_bytes(record.read_bytes()[:1000])
    assert store.get("room-a").info == first
    assert [v.version for v in store.versions("room-a")] == [first.version]
    second = store.put("room-a", small_basis(distance=45.0))
    assert not leftover.exists()
    assert store.current("room-a") == second


def test_unusable_directory_is_reported(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    store = FileStore(blocker / "store")
    with pytest.raises(StoreUnavailable, match="not a directory"):
        store.ping()
    with pytest.raises(StoreUnavailable, match="cannot create"):
        store.put("room-a", small_basis())


def test_read_only_directory_is_reported(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root ignores directory permissions")
    store = FileStore(tmp_path / "ro")
    store.put("room-a", small_basis())
    os.chmod(tmp_path / "ro" / "room-a", 0o555)
    try:
        with pytest.raises(StoreUnavailable, match="cannot write"):
            store.put("room-a", small_basis(distance=45.0))
        assert store.get("room-a").info.fingerprint == small_basis().fingerprint
    finally:
        os.chmod(tmp_path / "ro" / "room-a", 0o755)


def test_runtime_records_in_a_read_only_directory_are_reported(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root ignores directory permissions")
    store = FileStore(tmp_path / "ro")
    store.put_definition("ward-1", {"access_point": "ap"}, "f" * 64)
    os.chmod(tmp_path / "ro" / ".runtime", 0o555)
    try:
        with pytest.raises(StoreUnavailable, match="cannot write"):
            store.put_definition("ward-1", {"access_point": "other"}, "e" * 64)
        with pytest.raises(StoreUnavailable, match="cannot write"):
            store.put_build_status(BuildStatus("ward-1", "building", "f" * 64))
        with pytest.raises(StoreUnavailable, match="cannot delete"):
            store.delete_ler("ward-1")
        assert store.definitions()["ward-1"].definition == {"access_point": "ap"}
    finally:
        os.chmod(tmp_path / "ro" / ".runtime", 0o755)


@pytest.mark.parametrize(
    ("url", "root", "retention"),
    [
        (None, ".precoder-store", 3),
        ("", ".precoder-store", 3),
        ("some/dir", "some/dir", 3),
        ("/abs/dir", "/abs/dir", 3),
        ("file:///abs/dir", "/abs/dir", 3),
        ("file://rel/dir?retention=7", "rel/dir", 7),
    ],
)
def test_open_store_file_urls(url, root, retention):
    store = open_store(url)
    assert isinstance(store, FileStore)
    assert str(store.root) == root
    assert store.retention == retention


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("s3://bucket/x", "unsupported store URL 's3://bucket/x'"),
        ("file://", "names no directory"),
        ("file:///x?retention=0", "retention must be an integer >= 1"),
        ("file:///x?retention=many", "retention must be an integer >= 1"),
        ("file:///x?colour=red", "unknown parameter"),
    ],
)
def test_open_store_refuses_bad_urls(url, message):
    with pytest.raises(InvalidStoreUrl, match=message.replace("?", r"\?")):
        open_store(url)


def test_default_store_is_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    basis = small_basis()
    open_store(None).put("room-a", basis)
    assert (tmp_path / ".precoder-store" / "room-a" / CURRENT_FILE).exists()
    assert_same_bits(open_store(str(tmp_path / ".precoder-store")).get("room-a").basis, basis)


def test_a_format_1_record_written_before_3d_is_read_at_z_zero_with_its_fingerprint():
    # tests/data/format1-record.lerb: written by the code before 3-D (format 1: positions
    # (N, 2) and (Q, 2)) for a 16-element ULA and a 4 x 4 wavelength box.
    from nearfield.basis import basis_fingerprint
    from nearfield.decompose import build_basis
    from nearfield.geometry import ArrayGeometry, Rectangle
    from precoder.store import codec

    record = (Path(__file__).parent / "data" / "format1-record.lerb").read_bytes()
    info, basis = codec.decode(record, "format1-record.lerb")
    elements = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    points = Rectangle(40, 44, 30, 34).sample(1.0)
    assert basis.elements_wl.shape == (16, 3)
    assert not basis.elements_wl[:, 2].any()
    np.testing.assert_array_equal(basis.points_wl, points)
    assert info.fingerprint == basis.fingerprint == basis_fingerprint(elements, points)
    # Today's builder gives the same basis on 2-D, to rounding and a unitary turn of its
    # vectors (the SVD of the sketch is taken another way since): the record stays valid.
    today = build_basis(elements, points)
    assert basis.rank == today.rank
    r = basis.rank
    # Relative to sigma_1: the smallest kept values (1e-9 of it) move with the BLAS path.
    assert_close(basis.singular_values[:r], today.singular_values[:r], rel=1e-12)
    # The subspace of the well-separated values only: a direction whose singular value is
    # 1e-9 of sigma_1 is fixed only to about eps / 1e-9 (the reconstruction B S is exact).
    well = int(np.count_nonzero(basis.singular_values[:r] > 1e-6 * basis.singular_values[0]))
    old, new = basis.B[:, :well], today.B[:, :well]
    assert_close(old @ old.conj().T, new @ new.conj().T, rel=1e-10, scale=1.0)
    np.testing.assert_allclose(basis.B @ basis.S, today.B @ today.S, atol=1e-12)
    assert basis.radio.is_paper_model
