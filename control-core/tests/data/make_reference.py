#!/usr/bin/env python3
"""Reference values for control-core's filter and Welch tests, computed with scipy.

Run from anywhere (python3 with numpy and scipy):

    python3 control-core/tests/data/make_reference.py

It writes filter_reference.json and welch_reference.json next to this script. The
input signals are generated here (fixed formula + numpy seeded noise) and stored in
the JSON files, so the Rust tests need neither python nor a matching RNG.
Floats are written with repr() precision (round-trip exact).
"""
import json
import os

import numpy as np
import scipy
import scipy.signal as sg
from scipy.optimize import brentq

HERE = os.path.dirname(os.path.abspath(__file__))


def signals():
    rng = np.random.default_rng(20240607)
    t = np.arange(1000) / 100.0
    # A pass-like signal at 100 Hz: slow trend + 0.5 Hz + 8 Hz + noise, with offsets at
    # both ends so the odd extension and lfilter_zi matter.
    pass_like = (
        2.0
        + 0.3 * t
        + 1.5 * np.sin(2 * np.pi * 0.5 * t)
        + 0.4 * np.sin(2 * np.pi * 8.0 * t + 0.3)
        + 0.2 * rng.standard_normal(t.size)
    )
    step = np.where(np.arange(200) < 80, -1.0, 3.0) + 0.05 * rng.standard_normal(200)
    short = np.cos(np.arange(16) * 0.7) + 0.5  # just above padlen for order 4 (15)
    white = rng.standard_normal(4096) * 1.7 + 0.8
    coloured = sg.lfilter([1.0], [1.0, -0.9], rng.standard_normal(3001))
    return {
        "pass_like": pass_like,
        "step": step,
        "short": short,
        "white": white,
        "coloured": coloured,
    }


def main():
    sig = signals()
    butter_cases = [
        (order, fc, fs)
        for order in range(1, 9)
        for (fc, fs) in [(3.0, 100.0), (20.0, 100.0), (0.1, 1.0), (45.0, 100.0)]
    ]
    butter = []
    for order, fc, fs in butter_cases:
        b, a = sg.butter(order, fc, fs=fs)
        butter.append(
            {"order": order, "cutoff_hz": fc, "fs_hz": fs, "b": list(b), "a": list(a),
             "zi": list(sg.lfilter_zi(b, a))}
        )

    filt_cases = [
        (2, 3.0, 100.0, "pass_like"),
        (4, 3.0, 100.0, "pass_like"),
        (4, 20.0, 100.0, "pass_like"),
        (1, 3.0, 100.0, "pass_like"),
        (3, 10.0, 100.0, "step"),
        (2, 3.0, 100.0, "step"),
        (4, 3.0, 100.0, "short"),
        (6, 10.0, 100.0, "pass_like"),
    ]
    filtfilt = []
    for order, fc, fs, name in filt_cases:
        b, a = sg.butter(order, fc, fs=fs)
        x = sig[name]
        filtfilt.append(
            {
                "order": order,
                "cutoff_hz": fc,
                "fs_hz": fs,
                "signal": name,
                "filtfilt": list(sg.filtfilt(b, a, x)),
                "lfilter": list(sg.lfilter(b, a, x)),
            }
        )

    welch_cases = [
        ("white", 100.0, 256),
        ("white", 100.0, 255),  # odd segment: no Nyquist bin
        ("white", 1.0, 64),
        ("coloured", 100.0, 256),  # length not a multiple of the step
        ("coloured", 50.0, 3001),  # one segment covering the whole signal
        ("pass_like", 100.0, 128),
    ]
    welch = []
    for name, fs, nperseg in welch_cases:
        f, p = sg.welch(sig[name], fs=fs, nperseg=nperseg)
        welch.append(
            {"signal": name, "fs_hz": fs, "nperseg": nperseg, "freq_hz": list(f), "density": list(p)}
        )

    meta = {
        "generator": "control-core/tests/data/make_reference.py",
        "scipy": scipy.__version__,
        "numpy": np.__version__,
    }
    signals_json = {k: list(v) for k, v in sig.items()}
    with open(os.path.join(HERE, "filter_reference.json"), "w") as fh:
        json.dump({"meta": meta, "signals": signals_json, "butter": butter, "filtfilt": filtfilt},
                  fh, indent=None)
        fh.write("\n")
    with open(os.path.join(HERE, "welch_reference.json"), "w") as fh:
        json.dump({"meta": meta, "signals": signals_json, "welch": welch}, fh, indent=None)
        fh.write("\n")
    with open(os.path.join(HERE, "dob_reference.json"), "w") as fh:
        json.dump({"meta": meta, "dob": dob_reference()}, fh, indent=1)
        fh.write("\n")


def dob_reference():
    """G_DOBu of section 4.2.2 with Table 3.1 (K_v deg→rad) and Table 4.2 linear gains:
    -3 dB cut-off (last downward crossing of 1/sqrt(2), refined with brentq) and the
    2 % settling time of scipy.signal.step on a 0.1 ms grid."""
    joints = [
        ("boom", 5.20, 0.10, 6.0, 300.0, 2000.0),
        ("stick", 3.95, 0.10, 6.0, 325.0, 1200.0),
        ("bucket", 9.16, 0.05, 10.0, 300.0, 800.0),
    ]
    out = []
    for name, kv_deg, tau, l1, l2, l3 in joints:
        kv = kv_deg * np.pi / 180.0
        num = [kv * l3]
        den = [tau, l1 * tau + 1.0, l2 * tau + l1, kv * l3]

        def mag(w):
            return abs(np.polyval(num, 1j * w) / np.polyval(den, 1j * w))

        w = np.logspace(-3, 5, 200001)
        m = np.abs(np.polyval(num, 1j * w) / np.polyval(den, 1j * w))
        i = np.where(m >= 1 / np.sqrt(2))[0][-1]
        wc = brentq(lambda x: mag(x) - 1 / np.sqrt(2), w[i], w[i + 1], xtol=1e-14)
        t = np.arange(0.0, 20.0, 1e-4)
        _, y = sg.step((num, den), T=t)
        last_out = np.where(np.abs(y - 1.0) > 0.02)[0][-1]
        out.append(
            {
                "joint": name,
                "cutoff_rad_per_s": wc,
                "settling_s": float(t[last_out]),
                "settling_grid_s": 1e-4,
            }
        )
    return out


if __name__ == "__main__":
    main()
