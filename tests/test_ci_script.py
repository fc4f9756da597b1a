""".ci/run leaves nothing behind in the temporary folder, however its tests end.

The script is run for real, in a copy of the checkout's layout whose README
names a stand-in test command, with a stand-in ``python3`` on ``PATH`` (a
real virtual environment and pip upgrade would take a minute and the
network): what is checked is the script's own bookkeeping.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FAKE_PYTHON3 = """#!/bin/sh
# python3 -m venv DIR: a folder whose bin/activate puts a python that does nothing on PATH
if [ "$1" = "-m" ] && [ "$2" = "venv" ]; then
  mkdir -p "$3/bin"
  printf 'PATH="%s/bin:$PATH"\\n' "$3" > "$3/bin/activate"
  printf '#!/bin/sh\\nexit 0\\n' > "$3/bin/python"
  chmod +x "$3/bin/python"
  exit 0
fi
exit 1
"""


def ci_checkout(tmp_path: Path, test_command: str) -> tuple[Path, dict]:
    """A folder with .ci/run and a README naming ``test_command``; the environment to run it in."""
    checkout = tmp_path / "checkout"
    (checkout / ".ci").mkdir(parents=True)
    shutil.copy(ROOT / ".ci" / "run", checkout / ".ci" / "run")
    (checkout / "README.md").write_text(f"# x\n\n<!-- ci:test-command -->\n```\n{test_command}\n```\n")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text(FAKE_PYTHON3)
    (bin_dir / "python3").chmod(0o755)
    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "TMPDIR": str(system_tmp)}
    env.pop("CI_VENV", None)
    return checkout, env


# What a test run leaves in the temporary folder: pytest's, Ray's, torch's folders.
LITTER = 'mkdir -p "$TMPDIR/pytest-of-me" "$TMPDIR/ray/session_1" && touch "$TMPDIR/torchinductor_me"'


@pytest.mark.skipif(sys.platform != "linux" or shutil.which("bash") is None, reason="the CI script is bash on Linux")
@pytest.mark.parametrize("command, code", [(f"{LITTER} && echo tests passed", 0), (f"{LITTER} && exit 3", 3)])
def test_ci_leaves_nothing_in_the_temporary_folder(tmp_path, command, code):
    checkout, env = ci_checkout(tmp_path, command)
    done = subprocess.run(["bash", ".ci/run"], cwd=checkout, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == code, done.stderr
    assert list((tmp_path / "system-tmp").iterdir()) == []


@pytest.mark.skipif(sys.platform != "linux" or shutil.which("bash") is None, reason="the CI script is bash on Linux")
def test_ci_stopped_by_sigterm_leaves_nothing(tmp_path):
    checkout, env = ci_checkout(tmp_path, f'{LITTER} && touch "$TMPDIR/started" && sleep 30')
    process = subprocess.Popen(["bash", ".ci/run"], cwd=checkout, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 20
    while not list((tmp_path / "system-tmp").glob("*/tmp/started")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGTERM)  # the script and its test command, as a CI runner stops a job
    assert process.wait(timeout=20) == 143
    assert list((tmp_path / "system-tmp").iterdir()) == []
