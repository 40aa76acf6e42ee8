"""The parameters of both nodes: the one source of truth.

The nodes declare these; ``gimc docs`` writes params/*.yaml and docs/parameters.md from them;
``tests/test_layout.py`` checks that those files match; ``tests/test_params.py`` pins the ranges
against an independent table, and ``tests/test_param_refusals.py`` through the running nodes.
"""
from __future__ import annotations

from ..control.design import load_detector_thresholds
from ..control.detector import SWITCH_RULES
from ..control.plant import NOMINAL
from ..control.stepper import DETECTORS, EVIDENCE_HOLD_S, MODES, SWITCH_INITS
from .paramspec import ParamSpec

INT32_MAX = 2**31 - 1


def plant_specs() -> list[ParamSpec]:
    p = NOMINAL
    return [
        ParamSpec("timing", "realtime", "'realtime': 1 kHz on the wall clock; 'lockstep': sample k+1 "
                  "only once the command for sample k arrived (or lockstep_timeout_s)", "str",
                  choices=("realtime", "lockstep"), read_only=True),
        ParamSpec("rate_hz", 1000.0, "sample rate of the loop; the simulator still advances one 1 ms "
                  "sample per tick, so other rates are for timing benchmarks only (gimc bench --sweep)",
                  lo=100.0, hi=20000.0, unit="Hz", read_only=True),
        ParamSpec("lockstep_timeout_s", 0.1, "lockstep: how long to wait for the command of a sample "
                  "before advancing anyway (counted)", lo=0.001, hi=10.0, unit="s", read_only=True),
        ParamSpec("lockstep_latency_s", 0.0002, "lockstep: the simulated controller+transport latency "
                  "of every command", lo=0.0, hi=0.01, unit="s"),
        ParamSpec("seed", 0, "sensor-noise generator seed", "int", lo=0, hi=INT32_MAX, read_only=True),
        ParamSpec("true_state_every", 1, "publish true_state every N samples", "int", lo=1, hi=1000,
                  read_only=True),
        ParamSpec("wait_for_controller", True, "hold sample 0 until gap has wait_for_subscribers "
                  "subscribers and coil_current a publisher, and until the controller answers (real "
                  "time: a warm-up of at-rest samples before sample 0; lockstep: sample 0 re-sent)",
                  "bool", read_only=True),
        ParamSpec("wait_for_subscribers", 1, "with wait_for_controller: the gap subscribers to wait "
                  "for (2 = the controller and a recorder, so the bag has sample 0); with a scenario "
                  "file as many plant_clock subscribers too", "int", lo=1,
                  hi=100, read_only=True),
        ParamSpec("scenario_file", "", "a scenario file (docs/scenario-files.md): its plant: values are "
                  "set at start, its plant events applied at their samples (the same sample as offline; "
                  "lockstep: reproducible run to run); '' = none", "str", read_only=True),
        ParamSpec("rt_priority", 50, "SCHED_FIFO priority of the 1 kHz loop thread (0: normal; refused "
                  "without CAP_SYS_NICE / an rtprio limit: then a WARN and normal scheduling)", "int", lo=0, hi=99, read_only=True),
        ParamSpec("hot_path", "native", "real time: the samples' sleep -> publish -> wait -> integrate -> measure: "
                  "'native' (whole samples in one C call without the GIL, gimc_ros/ros/plantio.c pio_run, handing back "
                  "to Python only the samples that need it, /diagnostics loop_handbacks; built with gcc on first use; "
                  "if it cannot be, a WARN and 'python') or 'python'; 'native' integrates the simulator in C "
                  "(gimc_ros/ros/simstep.c, checked bit-identical to the Python at load; diagnostics key 'simulator'); "
                  "lockstep runs 'python'",
                  "str", choices=("native", "python"), read_only=True),
        ParamSpec("mass_kg", p.mass_kg, "ball mass (nominal 0.357 kg; Table II: 0.197 kg)",
                  lo=0.05, hi=2.0, unit="kg"),
        ParamSpec("delay_s", 0.0, "injected actuator/communication delay added to every command "
                  "(0.1 ms resolution)", lo=0.0, hi=0.01, unit="s"),
        ParamSpec("noise_std_m", 2e-6, "gap sensor white noise, standard deviation", lo=0.0, hi=1e-4,
                  unit="m"),
        ParamSpec("force_disturbance_N", 0.0, "constant external force on the ball, positive pushes "
                  "it down (away from the magnet)", lo=-5.0, hi=5.0, unit="N"),
        ParamSpec("sensor_gain", 1.0, "gap sensor gain fault: measured = gain x gap + bias + noise",
                  lo=0.5, hi=1.5),
        ParamSpec("sensor_bias_m", 0.0, "gap sensor bias fault", lo=-2e-3, hi=2e-3, unit="m"),
        ParamSpec("coil_gain", 1.0, "actuator gain: scales k of (9); 0.7 = a coil 30 % weaker",
                  lo=0.3, hi=1.5),
    ]


def controller_specs(threshold: float) -> list[ParamSpec]:
    dth = load_detector_thresholds()
    return [
        ParamSpec("threshold", threshold, "detector threshold J_th on |r| (m); default: the "
                  "calibrated value stored with the controllers", lo=0.0, hi=1e-2, lo_open=True, unit="m"),
        ParamSpec("mode", "auto", "'auto': the detector switch decides; 'k0': q never applied; "
                  "'k': q always applied (plain GIMC, y -> u map K)", "str", choices=MODES),
        ParamSpec("reference_m", 0.0, "gap set-point as an offset from X = 5 mm (positive = bigger "
                  "gap): 0.001 commands the 1 mm step", lo=-2e-3, hi=3e-3, unit="m"),
        ParamSpec("rule", "evidence", "switch rule: evidence (back to K0 once the fault has cleared, "
                  "docs/detection.md), memoryless (paper), latched (before issue 12), hysteresis, "
                  "backoff; changing it re-arms the switch", "str", choices=SWITCH_RULES),
        ParamSpec("detector", "combined", "detection statistics: 'combined' (|r| > J_th or energy > "
                  "E_th or persistent > S_th, set-point gate), 'residual' (|r| > J_th only, before "
                  "issue 12); changing it re-arms the switch", "str", choices=DETECTORS),
        ParamSpec("energy_threshold", dth["energy_threshold"], "E_th on the energy statistic (EWMA of "
                  "(f - r)^2, tau 0.3 s); default: the calibrated value stored with the controllers",
                  lo=0.0, hi=1e-6, lo_open=True, unit="m^2", read_only=True),
        ParamSpec("persistent_threshold", dth["persistent_threshold"], "S_th on the persistent statistic "
                  "(EWMA of (f - r)^2 clipped at 2e-10 m^2, tau 1 s: K0's limit cycles under J_th and E_th, "
                  "docs/detection.md); default: the calibrated value stored with the controllers",
                  lo=0.0, hi=1e-6, lo_open=True, unit="m^2", read_only=True),
        ParamSpec("evidence_hold_s", EVIDENCE_HOLD_S, "after the loop was late (stamp gap, late stamp, "
                  "plant stall): this long (+ the missed samples) no evidence switches on "
                  "(hold_evidence; window by gimc study stall)", lo=0.0, hi=2.0, unit="s", read_only=True),
        ParamSpec("switch_init", "bumpless", "what a switch-on does to the states: 'bumpless' (zero "
                  "Q's, observer re-seeded at the measurement: f = q = 0, the command continuous), "
                  "'k_reset' (zero K0's, the observer's and Q's: K from zero state), 'q_reset' (zero "
                  "Q's), 'running' (nothing, the paper's structure)", "str", choices=SWITCH_INITS),
        ParamSpec("ramp_s", 0.0, "time over which q's gain moves between 0 and 1 on a switch",
                  lo=0.0, hi=10.0, unit="s"),
        ParamSpec("scenario_file", "", "a scenario file (docs/scenario-files.md): its reference_m events "
                  "are applied at the measurement whose stamp is their plant time (sample 0's stamp: the "
                  "plant's plant_clock); '' = none", "str", read_only=True),
        ParamSpec("rt_priority", 50, "SCHED_FIFO priority of the measurement -> command thread (0: normal; "
                  "refused without CAP_SYS_NICE / an rtprio limit: then a WARN and normal scheduling)", "int", lo=0, hi=99, read_only=True),
        ParamSpec("hot_path", "native", "the measurement -> command path: 'native' (C without the GIL, "
                  "gimc_ros/ros/hotloop.c, built with gcc on first use and checked against the Python "
                  "step; if it cannot be, a WARN and 'python') or 'python'", "str", choices=("native", "python"),
                  read_only=True),
        ParamSpec("stale_after_s", 0.01, "no measurement for this long = measurements stale: "
                  "noticed (counted, logged, ERROR on /diagnostics at once); the plant keeps the last "
                  "command; must be below lost_peer_timeout_s", lo=0.002, hi=0.5, unit="s",
                  read_only=True),
        ParamSpec("lost_peer_timeout_s", 0.5, "no measurement for this long = lost peer: coil off "
                  "(the safe state), ERROR on /diagnostics, states re-initialised when measurements "
                  "return; above the host's pauses of one process (333 ms seen)", lo=0.002, hi=1.0, unit="s",
                  read_only=True),
        ParamSpec("autostart", True, "configure and activate at start-up (a managed node: with false it "
                  "waits for `ros2 lifecycle set /controller configure` and `activate`)", "bool", read_only=True),
        ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics", lo=0.1, hi=60.0, unit="s",
                  read_only=True),
    ]
