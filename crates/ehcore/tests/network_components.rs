//! The components a lab adds (relief and check valves, accumulator, motor and inertia,
//! compensated pump, line) against closed forms.

use ehcore::lanes::V;
use ehcore::network::*;
use std::sync::atomic::AtomicBool;

const BETA: f64 = 1.8e9;
const RHO: f64 = 850.0;

fn node(name: &str, kind: NodeKind, volume: f64, p0: f64, pressure: Option<f64>) -> NodeSpec {
    NodeSpec {
        name: name.into(),
        kind,
        volume,
        p0,
        beta_e: BETA,
        pressure: pressure.map(Signal::Const),
    }
}

fn vol(name: &str, volume: f64, p0: f64) -> NodeSpec {
    node(name, NodeKind::Volume, volume, p0, None)
}

fn alg(name: &str) -> NodeSpec {
    node(name, NodeKind::Algebraic, 0.0, 0.0, None)
}

fn fixed(name: &str, p: f64) -> NodeSpec {
    node(name, NodeKind::Fixed, 0.0, 0.0, Some(p))
}

fn comp(
    name: &str,
    kind: &str,
    ports: &[(&str, usize)],
    num: &[(&str, f64)],
    sig: &[(&str, f64)],
) -> CompSpec {
    CompSpec {
        name: name.into(),
        kind: kind.into(),
        ports: ports.iter().map(|(p, n)| (p.to_string(), *n)).collect(),
        num: num.iter().map(|(p, v)| (p.to_string(), *v)).collect(),
        sig: sig
            .iter()
            .map(|(p, v)| (p.to_string(), Signal::Const(*v)))
            .collect(),
    }
}

fn plan(
    nodes: Vec<NodeSpec>,
    mech: &[(&str, MechKind)],
    comps: Vec<CompSpec>,
    dt: f64,
    t_end: f64,
) -> Plan {
    Plan {
        fluid: Fluid {
            beta_e: BETA,
            rho: RHO,
            p_ref: 0.0,
        },
        nodes,
        mech: mech
            .iter()
            .map(|(m, k)| MechSpec {
                name: m.to_string(),
                kind: *k,
            })
            .collect(),
        comps,
        sim: NetSim {
            dt,
            t_end,
            method: NetMethod::Rk4,
            save_every: 1,
            t_skip: 0.0,
            p_min: f64::NEG_INFINITY,
            p_max: f64::INFINITY,
        },
    }
}

struct Out {
    net: Network,
    t: Vec<f64>,
    traj: Vec<f64>,
}

impl Out {
    fn sig(&self, name: &str) -> &[f64] {
        let s = self
            .net
            .signals
            .iter()
            .position(|n| n == name)
            .unwrap_or_else(|| panic!("no signal {name} in {:?}", self.net.signals));
        let nt = self.t.len();
        &self.traj[s * nt..(s + 1) * nt]
    }
    fn last(&self, name: &str) -> f64 {
        *self.sig(name).last().unwrap()
    }
}

fn run(p: &Plan) -> Out {
    let net = Network::new(p).unwrap();
    let (t, traj, end) = net.run_one(&AtomicBool::new(false));
    assert_eq!(end.status, 0, "{}", end.message);
    Out { net, t, traj }
}

fn source(name: &str, a: usize, b: usize, q: f64) -> CompSpec {
    comp(name, "flow-source", &[("a", a), ("b", b)], &[], &[("q", q)])
}

/// The root of an increasing g on [lo, hi] by bisection to rounding.
fn bisect(mut lo: f64, mut hi: f64, g: impl Fn(f64) -> f64) -> f64 {
    for _ in 0..200 {
        let m = 0.5 * (lo + hi);
        if g(m) > 0.0 {
            hi = m
        } else {
            lo = m
        }
    }
    0.5 * (lo + hi)
}

// ---------------------------------------------------------------------------------------
// relief valve

const P_CRACK: f64 = 10e6;
const P_FULL: f64 = 12e6;
const AREA_MAX: f64 = 1e-5;
const CD: f64 = 0.6;

fn relief(name: &str, a: usize, b: usize, tau: f64) -> CompSpec {
    comp(
        name,
        "relief-valve",
        &[("a", a), ("b", b)],
        &[
            ("p_crack", P_CRACK),
            ("p_full", P_FULL),
            ("area_max", AREA_MAX),
            ("cd", CD),
            ("tau", tau),
        ],
        &[],
    )
}

/// The poppet's flow at a drop p, written from the law.
fn poppet_q(p: f64, g_leak: f64) -> f64 {
    let area = AREA_MAX * ((p - P_CRACK) / (P_FULL - P_CRACK)).clamp(0.0, 1.0);
    CD * area * (2.0 / RHO).sqrt() * p.signum() * p.abs().sqrt() + g_leak * p
}

/// A flow source into a volume with a relief to tank settles where q = orifice(area(p), p):
/// static, with the poppet's lag, and on a node of no volume (solved at every step).
#[test]
fn relief_valve_holds_the_pressure_its_flow_needs() {
    let q = 1e-4;
    let p_exp = bisect(P_CRACK, P_FULL, |p| poppet_q(p, 0.0) - q);
    assert!(p_exp > P_CRACK + 0.1e6 && p_exp < P_FULL - 0.1e6, "{p_exp}");
    for tau in [0.0, 2e-3] {
        let p = plan(
            vec![fixed("T", 0.0), vol("P", 1e-4, 9e6)],
            &[],
            vec![source("Q", 0, 1, q), relief("R", 1, 0, tau)],
            1e-5,
            0.1,
        );
        let o = run(&p);
        let (pl, ql) = (o.last("p_P"), o.last("q_R"));
        assert!(
            (pl - p_exp).abs() < 1e-9 * p_exp,
            "tau {tau}: {pl} vs {p_exp}"
        );
        assert!((ql - q).abs() < 1e-9 * q, "tau {tau}: {ql}");
        // below the crack it is shut: the first samples fill the volume at Q·β/V
        let t1 = o.t[10];
        let p1 = o.sig("p_P")[10];
        assert!((p1 - (9e6 + q * BETA / 1e-4 * t1)).abs() < 1e-6 * p1);
    }
    // an algebraic node: every sample is the steady state
    let p = plan(
        vec![fixed("T", 0.0), alg("P")],
        &[],
        vec![source("Q", 0, 1, q), relief("R", 1, 0, 0.0)],
        1e-4,
        1e-2,
    );
    let o = run(&p);
    for &pi in o.sig("p_P") {
        assert!((pi - p_exp).abs() < 1e-12 * p_exp, "{pi} vs {p_exp}");
    }
    // a band that does not open upwards is refused in one line
    let mut p = p;
    p.comps[1].num[1].1 = P_CRACK;
    let e = Network::new(&p).err().unwrap();
    assert!(e.contains("network.R.p_full") && !e.contains('\n'), "{e}");
}

// ---------------------------------------------------------------------------------------
// check valve

fn check(name: &str, a: usize, b: usize, g_leak: f64) -> CompSpec {
    comp(
        name,
        "check-valve",
        &[("a", a), ("b", b)],
        &[
            ("p_crack", P_CRACK),
            ("p_full", P_FULL),
            ("area_max", AREA_MAX),
            ("cd", CD),
            ("g_leak", g_leak),
        ],
        &[],
    )
}

/// Between fixed pressures: open a → b (shut below the crack, partly in the band, fully above),
/// only its leakage b → a; and a flow pushed against it is held back.
#[test]
fn check_valve_opens_one_way() {
    let g = 1e-12;
    for dp in [-20e6, -11e6, 5e6, 11e6, 20e6] {
        let p = plan(
            vec![fixed("A", 1e6 + dp), fixed("B", 1e6)],
            &[],
            vec![check("C", 0, 1, g)],
            1e-4,
            1e-3,
        );
        let q = run(&p).last("q_C");
        let want = poppet_q(dp, g);
        assert!(
            (q - want).abs() <= 1e-14 * want.abs().max(1e-9),
            "Δp {dp}: {q} vs {want}"
        );
        if dp < 0.0 {
            assert_eq!(q, g * dp, "reverse: the leakage only");
        }
    }
    // a flow source pushing into A: flows through, at the pressure the valve needs
    let q = 5e-5;
    let p_exp = bisect(P_CRACK, P_FULL, |p| poppet_q(p, g) - q);
    let forward = plan(
        vec![fixed("T", 0.0), alg("A")],
        &[],
        vec![source("Q", 0, 1, q), check("C", 1, 0, g)],
        1e-4,
        1e-3,
    );
    assert!((run(&forward).last("p_A") - p_exp).abs() < 1e-12 * p_exp);
    // the reverse flow (into B, out through the valve b → a) only leaks: the pressure is q/g
    let reverse = plan(
        vec![fixed("T", 0.0), alg("B")],
        &[],
        vec![source("Q", 0, 1, q * 1e-6), check("C", 0, 1, g)],
        1e-4,
        1e-3,
    );
    let pb = run(&reverse).last("p_B");
    assert!((pb - q * 1e-6 / g).abs() < 1e-9 * pb, "{pb}");
}

// ---------------------------------------------------------------------------------------
// accumulator

/// A constant inflow into a node with an accumulator: the fluid stored, ∫C(p)dp from p0 with
/// C = (V + vf)/βe + dvf/dp and vf the polytropic fluid volume, equals Q·t at every sample
/// (gauge pressures, p_ref = 1e5). Below the precharge only the node's own volume fills.
#[test]
fn accumulator_follows_its_polytropic_curve() {
    let (q, vn) = (1e-3, 1e-4);
    let (v0, p_pre, n, p_ref) = (1e-3, 5e6, 1.4, 1e5);
    let net = |p0: f64, dt: f64, t_end: f64| {
        let mut p = plan(
            vec![fixed("T", 0.0), vol("P", vn, p0)],
            &[],
            vec![
                source("Q", 0, 1, q),
                comp(
                    "A",
                    "accumulator",
                    &[("p", 1)],
                    &[("v0", v0), ("p_pre", p_pre), ("n", n)],
                    &[],
                ),
            ],
            dt,
            t_end,
        );
        p.fluid.p_ref = p_ref;
        p
    };
    let pre = p_pre + p_ref;
    let vf = |p: f64| {
        let pa = p + p_ref;
        if pa > pre {
            v0 * (1.0 - (pre / pa).powf(1.0 / n))
        } else {
            0.0
        }
    };
    // ∫ from the precharge of vf dp (absolute pressures)
    let int_vf = |p: f64| {
        let pa = p + p_ref;
        if pa <= pre {
            return 0.0;
        }
        let e = 1.0 - 1.0 / n;
        v0 * (pa - pre) - v0 * pre.powf(1.0 / n) * (pa.powf(e) - pre.powf(e)) / e
    };
    let p0 = 6e6;
    let stored = |p: f64| (vn * p + int_vf(p)) / BETA + vf(p);
    let mut p = net(p0, 1e-5, 0.5);
    p.sim.save_every = 100;
    let o = run(&p);
    let (ps, vfs) = (o.sig("p_P"), o.sig("vf_A"));
    let mut worst = 0.0f64;
    for (k, &t) in o.t.iter().enumerate() {
        worst = worst.max((stored(ps[k]) - stored(p0) - q * t).abs() / (q * 0.5));
        assert!((vfs[k] - vf(ps[k])).abs() <= 1e-12 * v0);
    }
    assert!(
        worst < 1e-9,
        "stored fluid off Q·t by {worst:e} of the total"
    );
    // it took in half its volume (from about 12 % at p0)
    let last = o.last("vf_A");
    assert!(last > 0.55 * v0 && last < 0.7 * v0, "{last}");
    // below the precharge the node's own volume fills at Q·βe/V, then the accumulator takes it
    let o = run(&net(1e6, 1e-6, 1e-3));
    let t_pre = (p_pre - 1e6) * vn / (BETA * q);
    for (k, &t) in o.t.iter().enumerate() {
        if t < t_pre {
            let pe = 1e6 + q * BETA / vn * t;
            assert!((o.sig("p_P")[k] - pe).abs() < 1e-9 * pe, "t {t}");
            assert_eq!(o.sig("vf_A")[k], 0.0);
        }
    }
    assert!(o.last("vf_A") > 0.5 * q * 1e-3);
    // on a node of no volume its compliance would vanish below the precharge: refused
    let mut p = net(1e6, 1e-6, 1e-3);
    p.nodes[1].volume = 0.0;
    let e = Network::new(&p).err().unwrap();
    assert!(e.contains("node.P.volume") && !e.contains('\n'), "{e}");
}

// ---------------------------------------------------------------------------------------
// motor and inertia

fn inertia(name: &str, shaft: usize, j: f64, b: f64, fc: f64, torque: f64) -> CompSpec {
    comp(
        name,
        "inertia",
        &[("shaft", shaft)],
        &[
            ("j", j),
            ("b", b),
            ("fc", fc),
            ("fs", fc),
            ("vs", 1.0),
            ("v_eps", 1e-2),
            ("theta0", 0.0),
            ("omega0", 0.0),
        ],
        &[("torque", torque)],
    )
}

/// A motor across a fixed supply turning an inertia with viscous friction and a load torque:
/// ω(t) = ω∞·(1 − e^(−t/τ)), ω∞ = (d·Δp + τ_load)/b, τ = j/b; θ its integral; the flow d·ω
/// plus the leakage. With Coulomb friction the speed settles where the torques balance.
#[test]
fn motor_and_inertia_are_a_first_order_speed_response() {
    let (d, c_leak, ps) = (1e-6, 1e-12, 10e6);
    let (j, b, load) = (0.01, 0.05, -2.0);
    let rot = [("shaft", MechKind::Rotation)];
    let motor = comp(
        "M",
        "motor",
        &[("A", 0), ("B", 1), ("shaft", 0)],
        &[("d", d), ("c_leak", c_leak)],
        &[],
    );
    let p = plan(
        vec![fixed("S", ps), fixed("T", 0.0)],
        &rot,
        vec![motor.clone(), inertia("J", 0, j, b, 0.0, load)],
        1e-4,
        1.0,
    );
    let o = run(&p);
    let (w_inf, tau) = ((d * ps + load) / b, j / b);
    let (w, th, qm) = (o.sig("omega_shaft"), o.sig("theta_shaft"), o.sig("q_M"));
    for (k, &t) in o.t.iter().enumerate() {
        let we = w_inf * (1.0 - (-t / tau).exp());
        let the = w_inf * (t - tau * (1.0 - (-t / tau).exp()));
        assert!(
            (w[k] - we).abs() < 1e-10 * w_inf,
            "t {t}: ω {} vs {we}",
            w[k]
        );
        assert!(
            (th[k] - the).abs() < 1e-10 * w_inf,
            "t {t}: θ {} vs {the}",
            th[k]
        );
        assert!((qm[k] - (d * w[k] + c_leak * ps)).abs() < 1e-15 * d * w_inf);
    }
    // Coulomb friction fc (fs = fc): the speed where d·Δp + load = b·ω + fc·tanh(ω/v_eps)
    let fc = 1.5;
    let p = plan(
        vec![fixed("S", ps), fixed("T", 0.0)],
        &rot,
        vec![motor, inertia("J", 0, j, b, fc, load)],
        1e-4,
        6.0,
    );
    let w_exp = bisect(0.0, w_inf, |w| {
        b * w + fc * (w / 1e-2).tanh() - (d * ps + load)
    });
    let wl = run(&p).last("omega_shaft");
    assert!((wl - w_exp).abs() < 1e-9 * w_exp, "{wl} vs {w_exp}");
}

// ---------------------------------------------------------------------------------------
// compensated pump

fn cpump(name: &str, a: usize, b: usize, tau: f64, c_leak: f64) -> CompSpec {
    comp(
        name,
        "compensated-pump",
        &[("in", a), ("out", b)],
        &[
            ("d_max", 2e-6),
            ("p_set", 20e6),
            ("p_band", 1e6),
            ("c_leak", c_leak),
            ("tau", tau),
        ],
        &[("speed", 150.0)],
    )
}

/// A compensated pump into a volume with a laminar load to tank: d·speed = q_load fixes
/// p = p_set − p_band·q_load/(d_max·speed) (with the pump's leakage, the load's conductance
/// grows by c_leak), with and without the compensator's lag and on a node of no volume.
#[test]
fn compensated_pump_settles_in_its_band() {
    let (dmax, speed, p_set, band) = (2e-6, 150.0, 20e6, 1e6);
    let g = 1e-12; // about 6 % of the full flow at p_set
    for (tau, c_leak, volume) in [
        (0.0, 0.0, 1e-4),
        (5e-3, 0.0, 1e-4),
        (0.0, 2e-13, 1e-4),
        (0.0, 0.0, 0.0),
    ] {
        let dn = dmax * speed;
        let g_all = g + c_leak;
        // p = p_set − band·g_all·p/dn
        let p_exp = p_set / (1.0 + band * g_all / dn);
        let out = if volume > 0.0 {
            vol("P", volume, 0.0)
        } else {
            alg("P")
        };
        let p = plan(
            vec![fixed("T", 0.0), out],
            &[],
            vec![
                cpump("U", 0, 1, tau, c_leak),
                comp("L", "laminar", &[("a", 1), ("b", 0)], &[("g", g)], &[]),
            ],
            1e-5,
            0.4,
        );
        let o = run(&p);
        let pl = o.last("p_P");
        assert!(
            (pl - p_exp).abs() < 1e-9 * p_exp,
            "tau {tau} c_leak {c_leak}: {pl} vs {p_exp}"
        );
        // the lagged compensator rings at about 170 Hz with ζ ≈ 0.1: 0.4 s is 40 decay times
        let d = o.last("d_U");
        assert!(
            (d * speed - g_all * pl).abs() < 1e-9 * g * pl,
            "tau {tau} c_leak {c_leak}: {} vs {}",
            d * speed,
            g_all * pl
        );
    }
}

// ---------------------------------------------------------------------------------------
// line

/// The network's Jacobian ∂f/∂x at x = 0 by differences of its one right-hand side (the
/// line alone is linear, so they are exact to rounding).
fn jacobian(net: &Network) -> Vec<Vec<f64>> {
    let n = net.states.len();
    let mut w = Work::<1>::new(net, [&net.base]);
    let mut f0 = vec![V([0.0]); n];
    let x0 = vec![V([0.0]); n];
    net.eval(0.0, false, &x0, &mut f0, &mut w);
    let mut jac = vec![vec![0.0; n]; n];
    for j in 0..n {
        let mut x = x0.clone();
        x[j] = V([1.0]);
        let mut f = vec![V([0.0]); n];
        net.eval(0.0, false, &x, &mut f, &mut w);
        for i in 0..n {
            jac[i][j] = f[i].0[0] - f0[i].0[0];
        }
    }
    jac
}

fn mat_mul(a: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = a.len();
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| (0..n).map(|k| a[i][k] * b[k][j]).sum())
                .collect()
        })
        .collect()
}

fn solve(a: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
    let n = a.len();
    let mut m: Vec<Vec<f64>> = a
        .iter()
        .zip(b)
        .map(|(r, &v)| [r.clone(), vec![v]].concat())
        .collect();
    for c in 0..n {
        let piv = (c..n)
            .max_by(|&x, &y| m[x][c].abs().total_cmp(&m[y][c].abs()))
            .unwrap();
        m.swap(c, piv);
        for r in c + 1..n {
            let f = m[r][c] / m[c][c];
            for k in c..=n {
                m[r][k] -= f * m[c][k];
            }
        }
    }
    let mut x = vec![0.0; n];
    for c in (0..n).rev() {
        let s: f64 = (c + 1..n).map(|k| m[c][k] * x[k]).sum();
        x[c] = (m[c][n] - s) / m[c][c];
    }
    x
}

/// The lowest angular frequency of an undamped linear system x' = A·x: the smallest
/// eigenvalue ω² of −A² by inverse iteration.
fn lowest_omega(a: &[Vec<f64>]) -> f64 {
    let m: Vec<Vec<f64>> = mat_mul(a, a)
        .into_iter()
        .map(|r| r.into_iter().map(|v| -v).collect())
        .collect();
    let n = a.len();
    let mut x: Vec<f64> = (0..n).map(|i| 1.0 + i as f64 * 0.37).collect();
    let mut lam = 0.0;
    for _ in 0..200 {
        let y = solve(&m, &x);
        let ny = y.iter().map(|v| v * v).sum::<f64>().sqrt();
        let nx = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        lam = nx / ny;
        x = y.iter().map(|v| v / ny).collect();
    }
    lam.sqrt()
}

fn line(name: &str, a: usize, b: usize, r: f64, len: f64, area: f64, seg: usize) -> CompSpec {
    comp(
        name,
        "line",
        &[("a", a), ("b", b)],
        &[
            ("r", r),
            ("l", RHO * len / area),
            ("volume", area * len),
            ("segments", seg as f64),
            ("q0", 0.0),
        ],
        &[],
    )
}

/// A lossless line from a fixed pressure to a closed end: its lowest resonance, from the
/// network's Jacobian, converges to the quarter wave c/(4L), c = sqrt(βe/ρ), as the segments
/// grow; one segment is √2·c/L / (π/2·c/L) − 1 ≈ −10 % off, the error falls as 1/n².
#[test]
fn line_converges_to_the_quarter_wave() {
    let (len, area) = (5.0, 7.85e-5);
    let c = (BETA / RHO).sqrt();
    let f_qw = c / (4.0 * len);
    let mut errs = Vec::new();
    for seg in [1, 4, 16] {
        let p = plan(
            vec![fixed("S", 0.0), vol("E", 0.0, 0.0)],
            &[],
            vec![line("W", 0, 1, 0.0, len, area, seg)],
            1e-5,
            1e-3,
        );
        let net = Network::new(&p).unwrap();
        assert_eq!(net.states.len(), 2 * seg);
        let f = lowest_omega(&jacobian(&net)) / (2.0 * std::f64::consts::PI);
        errs.push(f / f_qw - 1.0);
    }
    // one lumped section: ω = sqrt(2·βe/(ρ·L²)), exactly
    let one = (2.0 * BETA / (RHO * len * len)).sqrt() / (2.0 * std::f64::consts::PI);
    assert!((errs[0] - (one / f_qw - 1.0)).abs() < 1e-12, "{errs:?}");
    assert!(errs[0] < -0.09 && errs[0] > -0.11, "{errs:?}");
    assert!(errs[1].abs() < 1e-2 && errs[2].abs() < 1e-3, "{errs:?}");
    // the error falls as 1/n²: 4× the segments, about 16× smaller
    let ratio = errs[1] / errs[2];
    assert!(ratio > 12.0 && ratio < 20.0, "{errs:?}");
}

/// With resistance, every segment count carries the steady flow pa − pb = r·q into a leak,
/// and a simulated ring-down of the closed line rings at the Jacobian's frequency.
#[test]
fn line_steady_flow_and_ring_down() {
    let (len, area, r, g) = (5.0, 7.85e-5, 1e10, 1e-10);
    let ps = 10e6;
    let q_exp = ps / (r + 1.0 / g);
    for seg in [1, 3] {
        let p = plan(
            vec![fixed("S", ps), vol("E", 1e-5, 0.0)],
            &[],
            vec![
                line("W", 0, 1, r, len, area, seg),
                comp("L", "laminar", &[("a", 1), ("b", 2)], &[("g", g)], &[]),
            ],
            1e-5,
            2.0,
        );
        let mut p = p;
        p.nodes.push(fixed("T", 0.0));
        let o = run(&p);
        assert!(
            (o.last("q_W") - q_exp).abs() < 1e-9 * q_exp,
            "{seg}: {}",
            o.last("q_W")
        );
        assert!((o.last("p_E") - q_exp / g).abs() < 1e-9 * ps);
    }
    // ring-down of one lossless section closed at E from a start flow: p_E = q0·Z·sin(ωt)
    let (lh, vh) = (RHO * len / area, area * len);
    let mut p = plan(
        vec![fixed("S", 0.0), vol("E", 0.0, 0.0)],
        &[],
        vec![line("W", 0, 1, 0.0, len, area, 1)],
        1e-6,
        0.02,
    );
    p.comps[0].num[4].1 = 1e-4;
    let o = run(&p);
    let cap = 0.5 * vh / BETA;
    let w = 1.0 / (lh * cap).sqrt();
    let z = (lh / cap).sqrt();
    for (k, &t) in o.t.iter().enumerate().step_by(97) {
        let pe = 1e-4 * z * (w * t).sin();
        assert!((o.sig("p_E")[k] - pe).abs() < 1e-8 * 1e-4 * z, "t {t}");
    }
}
