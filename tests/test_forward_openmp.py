"""prefer_passive_wait: set before libgomp loads, an explicit setting wins, too late is said."""

import os
import subprocess
import sys

import pytest

PROBE = """
import os, sys
{before}
from smarttrack.forward.openmp import prefer_passive_wait
print(prefer_passive_wait(), os.environ.get("OMP_WAIT_POLICY"))
"""


def probe(env_policy: str | None, before: str = "") -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(before=before)], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


@pytest.mark.parametrize(
    ("env_policy", "before", "expected"),
    [
        (None, "", "True PASSIVE"),
        ("ACTIVE", "", "False ACTIVE"),  # the site's explicit choice is kept
        ("passive", "", "True passive"),
        (None, "import finufft", "False None"),  # libgomp has read the environment: too late, and said so
    ],
)
def test_policy_is_set_only_where_it_can_still_take_effect(env_policy, before, expected):
    assert probe(env_policy, before) == expected


@pytest.mark.zenoh  # imports the server's and the client's entry modules in a process of its own
def test_the_entry_points_set_it_before_finufft_loads():
    """smart-server, smart-client and make bench import no finufft before their main() runs."""
    code = (
        "import sys\n"
        "import smarttrack.server.main, smarttrack.client.main, smarttrack.client.bench\n"
        "smarttrack.client.main.build_parser()\n"
        "print('finufft' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
