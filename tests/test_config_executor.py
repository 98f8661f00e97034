"""Config parsing (types, enums, unknown keys) and the executor (ordered results, same in every kind)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from adjustment.rotation import AngleConvention
from pipeline.config import ConfigError, config_to_dict, option, parse_config
from pipeline.executor import SerialExecutor, make_executor, map_with_progress


@dataclass(frozen=True, kw_only=True)
class Conf:
    sigma_m: float = option(0.1, "a sigma, m")
    n: int = option(3, "a count")
    conv: AngleConvention = option(AngleConvention.PHI_OMEGA_KAPPA, "angles")
    pair: tuple[float, float] = option((0.0, 0.0), "two numbers")
    names: tuple[str, ...] = option((), "names")


def test_parse_converts_and_checks():
    text = '[s]\nsigma_m = 1\nconv = "omega_phi_kappa"\npair = [1, 2.5]\nnames = ["a", "b"]\n'
    c = parse_config(Conf, {"sigma_m": 1, "conv": "omega_phi_kappa", "pair": [1, 2.5], "names": ["a", "b"]},
                     "p.toml", "s", text)
    assert c.sigma_m == 1.0 and isinstance(c.sigma_m, float)
    assert c.conv is AngleConvention.OMEGA_PHI_KAPPA and c.pair == (1.0, 2.5) and c.names == ("a", "b")
    assert config_to_dict(c)["conv"] == "omega_phi_kappa"


@pytest.mark.parametrize("table, fragment", [
    ({"sigma": 1.0}, "unknown option 'sigma'; known options: sigma_m, n, conv, pair, names"),
    ({"n": 2.5}, "expected an integer"),
    ({"n": True}, "expected an integer"),
    ({"sigma_m": "0.1"}, "expected a number"),
    ({"conv": "kappa_first"}, "'phi_omega_kappa'"),
    ({"pair": [1.0]}, "expected 2 values"),
])
def test_parse_rejects(table, fragment):
    text = "[s]\n" + "\n".join(f"{k} = {v!r}" for k, v in table.items()) + "\n"
    with pytest.raises(ConfigError) as e:
        parse_config(Conf, table, "p.toml", "s", text)
    assert fragment in str(e.value)
    assert str(e.value).startswith("p.toml:2:")


def _square(x):
    return x * x


@pytest.mark.parametrize("kind", ["serial", "thread", "process"])
def test_executors_agree(kind):
    ex = make_executor(kind, workers=2)
    try:
        out = map_with_progress(ex, _square, range(20), "test", quiet=True)
    finally:
        ex.shutdown()
    assert out == [i * i for i in range(20)]


def test_serial_executor_propagates_errors():
    f = SerialExecutor().submit(np.linalg.inv, np.zeros((2, 2)))
    with pytest.raises(np.linalg.LinAlgError):
        f.result()
