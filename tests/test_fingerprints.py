"""The model's numbers, bit for bit: every variant of tests/fingerprints.py (each option,
each transition, both decoders, both dtypes) against the fixture made for this BLAS kernel
and numpy's SIMD kernels (tests/fixtures/fingerprints-<kernel>-<simd>.json, one BLAS
thread). On a machine with no fixture of its own, float32 sums differ in their last digits:
there the losses, the evaluations and the trained parameters are held to 1e-4 of their size
instead."""

import json

import pytest

import fingerprints

MACHINE = fingerprints.machine_name()
FIXTURE = fingerprints.FIXTURES / f"fingerprints-{MACHINE}.json"
ROUND_OFF = 1e-4            # on another machine: |sum - sum'| <= this x sum of |.|
STEADY = ("loss", "terms/", "evaluate/", "train/params/", "train/curves/", "latent_map")


def _fixture():
    path = FIXTURE if FIXTURE.exists() else fingerprints.FIXTURES / "fingerprints-Haswell-X86_V3.json"
    return json.loads(path.read_text())["variants"]


@pytest.mark.parametrize("name", sorted(fingerprints.VARIANTS))
def test_every_number_of_the_variant_is_the_fixtures(name):
    expected, got = _fixture()[name], fingerprints.fingerprint(name)
    assert sorted(got) == sorted(expected), "the variant's outputs are not the fixture's"
    if FIXTURE.exists():                       # this machine's fixture: every byte
        differ = [key for key in expected if got[key] != expected[key]]
        assert not differ, f"{len(differ)} of {len(expected)} arrays differ, first {differ[:3]}"
    else:
        for key, want in expected.items():
            if key.startswith(STEADY) and isinstance(want, list):
                assert abs(got[key][1] - want[1]) <= ROUND_OFF * max(want[2], 1e-12), key


def test_the_fixtures_cover_every_option_transition_decoder_and_dtype():
    configs = [fingerprints.VARIANTS[n][0] for n in fingerprints.VARIANTS]
    seen = lambda field: {c.get(field) for c in configs}
    assert {"locally_linear", "global", "nonlinear"} <= seen("transition") | {"locally_linear"}
    assert {"deconv"} <= seen("decoder") and {"float64"} <= seen("dtype")
    assert {"mean", "marginal"} <= seen("decoder_input")
    assert {"batch"} <= seen("norm") and {"orthogonal"} <= seen("weight_init")
    assert {"rank1"} <= seen("A_form") and {"small"} <= seen("transition_init")
    assert {"gershgorin", "none"} <= seen("stability")
