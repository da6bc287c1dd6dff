"""`ehpy stability` on a lab plant with a sampled law also reports the sampled loop with the
servo valve, the two chambers and the DSP's delay at the run's start (docs/linear.md), beside the
guidance's check of the same loop at its own operating point; on the paper's plant it says nothing more."""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_cli import ehpy_cli

control = pytest.importorskip("control")


def test_lab_servo_stability_reports_the_lab_sampled_loop():
    import ehpy
    p = ehpy_cli("stability", "lab-servo")
    assert p.returncode in (0, 3), p.stderr
    m = re.search(r"at the run's start \(linearised at t = 0 s.*\): spectral radius ([\d.]+) \((\w+)\), dominant pole at (\d+) Hz",
                  p.stdout)
    assert m, p.stdout
    r, verdict, f = float(m.group(1)), m.group(2), float(m.group(3))
    cl = ehpy.linearize("lab-servo", loop="closed", at=0.0)
    poles = np.asarray(cl.poles())
    assert r == pytest.approx(np.max(np.abs(poles)), abs=1e-4)
    assert verdict == ("stable" if r < 1 else "UNSTABLE")
    # the run itself rings near this frequency from the start (docs/studies.md: near 260 Hz)
    r_sim = ehpy.simulate(ehpy.Scenario.builtin("lab-servo").replace(**{"sim.t_end": 0.3, "sim.t_skip": 0.0}))
    t, u = np.asarray(r_sim.t), np.asarray(r_sim["u"])
    sel = (t > 0.02) & (t < 0.3)
    x = u[sel] - u[sel].mean()
    freqs = np.fft.rfftfreq(len(x), t[1] - t[0])
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    f_run = freqs[np.argmax(spec * (freqs > 50))]
    assert abs(f_run - f) / f < 0.15


def test_paper_stability_has_no_lab_line():
    p = ehpy_cli("stability", "paper")
    assert "at the run's start (linearised" not in p.stdout
