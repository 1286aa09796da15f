"""``smart-client prepare``: fills the cache a server uses, from a header file or an MRD file."""

from __future__ import annotations

import json

import pytest
from server_helpers import REPO, synthetic_lines

from smarttrack.client.main import main
from smarttrack.protocol.codec import header_to_dict
from smarttrack.protocol.mrd import write_mrd
from smarttrack.server.configure import ConfigureEstimator, templates_cached
from smarttrack.simulation.sequence import small_header

CONFIG = str(REPO / "configs" / "spheres.toml")


@pytest.mark.slow  # builds the spheres chain's templates from scratch
def test_client_prepare_builds_the_templates_once_and_then_finds_them(tmp_path, capsys):
    from smarttrack.pipelines.chain import load_chain

    header = small_header("prep-1")
    header_file = tmp_path / "protocol.json"
    header_file.write_text(json.dumps(header_to_dict(header)))
    cache = tmp_path / "cache"
    chain = load_chain(CONFIG)
    assert templates_cached(chain, header, cache) is False
    assert main(["prepare", "--header", str(header_file), "--config", CONFIG, "--cache-dir", str(cache), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["templates"] == "miss" and first["header_hash"] == header.reconstruction_hash()
    built = [path for path, size in first["created"] if path.startswith("templates/") and size > 0]
    assert len(built) == 1 and (cache / built[0]).exists()
    assert first["configure_s"] > first["warm_configure_s"] > 0
    assert "wisdom" in first["fftw_wisdom"]
    assert templates_cached(chain, header, cache) is True
    # The measured times make the next estimate: a cold one per plane, a warm one for this process, which
    # configured this reconstruction already (its spreading operators shared).
    # (cold-fresh, cold-planned or cold-repeated, after what this process configured in earlier tests)
    times = ConfigureEstimator(cache).snapshot()["measured_s"]
    assert len(times) == 2 and "warm-repeated" in times and any(k.startswith("cold-") for k in times)

    # The same protocol from an MRD file (another uid, same reconstruction): found in the cache.
    scan = small_header("prep-2")
    mrd = tmp_path / "scan.h5"
    write_mrd(mrd, scan, (ln for _, ln in synthetic_lines(scan, 1)))
    assert scan.reconstruction_hash() == header.reconstruction_hash()
    assert main(["prepare", "--mrd", str(mrd), "--config", CONFIG, "--cache-dir", str(cache)]) == 0
    text = capsys.readouterr().out
    assert "(templates: hit)" in text and "nothing new" in text and "configures a session in" in text


def test_client_prepare_refuses_what_it_cannot_use(tmp_path, capsys):
    cache = str(tmp_path / "cache")
    assert main(["prepare", "--header", str(tmp_path / "missing.json"), "--config", CONFIG, "--cache-dir", cache]) == 2
    assert "missing.json" in capsys.readouterr().err
    mrd_as_header = tmp_path / "scan.h5"
    mrd_as_header.write_bytes(b"")
    assert main(["prepare", "--header", str(mrd_as_header), "--config", CONFIG, "--cache-dir", cache]) == 2
    assert "--mrd" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"matrix": [64, 64]}')
    assert main(["prepare", "--header", str(bad), "--config", CONFIG, "--cache-dir", cache]) == 2
    assert "bad.json" in capsys.readouterr().err
    tiny = small_header("prep-tiny", matrix=(4, 4), fov_mm=(4.8, 4.8), n_samples=8, sample_time_us=144.0)
    (tmp_path / "tiny.json").write_text(json.dumps(header_to_dict(tiny)))
    assert main(["prepare", "--header", str(tmp_path / "tiny.json"), "--config", CONFIG, "--cache-dir", cache]) == 1
    assert "cannot serve" in capsys.readouterr().err
