"""``python -m service`` refuses bad settings at once, with a message and exit status 2."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import PAPER_CONFIG, ROOT


def run_service(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PRECODER_")}
    return subprocess.run(
        [sys.executable, "-m", "service", *args],
        cwd=ROOT,
        env={**clean, **(env or {})},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "config"),
        (("--config", "does-not-exist.yaml"), "does not exist"),
        (("--config", str(PAPER_CONFIG), "--store", "ftp://somewhere"), "unsupported store URL"),
        (("--config", str(PAPER_CONFIG), "--workers", "0"), "workers"),
    ],
)
def test_bad_settings_exit_2_with_a_message(args, message):
    result = run_service(*args)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_an_invalid_configuration_names_the_bad_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(PAPER_CONFIG.read_text().replace("threshold_db: -80", "threshold_db: 3"))
    result = run_service(env={"PRECODER_CONFIG": str(bad)})
    assert result.returncode == 2
    assert "lers.room-a.threshold_db" in result.stderr
