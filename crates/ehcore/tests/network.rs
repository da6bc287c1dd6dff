//! The network core against closed forms, a hand solve, and the pump circuit's own simulator.

use ehcore::common::table::Table;
use ehcore::model::circuit::{self, CircuitConfig};
use ehcore::network::*;
use std::sync::atomic::AtomicBool;

fn vol(name: &str, volume: f64, p0: f64, beta: f64) -> NodeSpec {
    NodeSpec {
        name: name.into(),
        kind: NodeKind::Volume,
        volume,
        p0,
        beta_e: beta,
        pressure: None,
    }
}

fn alg(name: &str) -> NodeSpec {
    NodeSpec {
        kind: NodeKind::Algebraic,
        ..vol(name, 0.0, 0.0, 1e9)
    }
}

fn fixed(name: &str, p: f64) -> NodeSpec {
    NodeSpec {
        kind: NodeKind::Fixed,
        pressure: Some(Signal::Const(p)),
        ..vol(name, 0.0, 0.0, 1e9)
    }
}

fn comp(
    name: &str,
    kind: &str,
    ports: &[(&str, usize)],
    num: &[(&str, f64)],
    sig: &[(&str, Signal)],
) -> CompSpec {
    CompSpec {
        name: name.into(),
        kind: kind.into(),
        ports: ports.iter().map(|(p, n)| (p.to_string(), *n)).collect(),
        num: num.iter().map(|(p, v)| (p.to_string(), *v)).collect(),
        sig: sig
            .iter()
            .map(|(p, s)| (p.to_string(), s.clone()))
            .collect(),
    }
}

fn c(v: f64) -> Signal {
    Signal::Const(v)
}

fn plan(nodes: Vec<NodeSpec>, mech: &[&str], comps: Vec<CompSpec>, dt: f64, t_end: f64) -> Plan {
    Plan {
        fluid: Fluid {
            beta_e: 1.8e9,
            rho: 850.0,
            p_ref: 0.0,
        },
        nodes,
        mech: mech
            .iter()
            .map(|m| MechSpec {
                name: m.to_string(),
                kind: MechKind::Translation,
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

fn mass(name: &str, body: usize, m: f64, b: f64, k: f64) -> CompSpec {
    comp(
        name,
        "mass",
        &[("body", body)],
        &[
            ("m", m),
            ("b", b),
            ("k", k),
            ("fc", 0.0),
            ("fs", 0.0),
            ("vs", 1e-3),
            ("v_eps", 1e-4),
            ("x0", 0.0),
            ("v0", 0.0),
        ],
        &[("force", c(0.0))],
    )
}

fn cylinder(name: &str, a: usize, b: usize, rod: usize, area: f64, v0: f64) -> CompSpec {
    comp(
        name,
        "cylinder",
        &[("A", a), ("B", b), ("rod", rod)],
        &[
            ("aa", area),
            ("ab", area),
            ("va0", v0),
            ("vb0", v0),
            ("cil", 0.0),
            ("cel", 0.0),
            ("x_min", f64::NEG_INFINITY),
            ("x_max", f64::INFINITY),
            ("stop_k", 1e9),
            ("stop_b", 1e5),
            ("stop_delta", 1e-4),
        ],
        &[],
    )
}

fn orifice(name: &str, a: usize, b: usize, cd: f64, area: Signal) -> CompSpec {
    comp(
        name,
        "orifice",
        &[("a", a), ("b", b)],
        &[("cd", cd), ("p_lam", 0.0)],
        &[("area", area)],
    )
}

fn laminar(name: &str, a: usize, b: usize, g: f64) -> CompSpec {
    comp(name, "laminar", &[("a", a), ("b", b)], &[("g", g)], &[])
}

#[test]
fn orifice_between_fixed_pressures() {
    let (pa, pb, cd, area, rho) = (10e6, 2e6, 0.6, 1e-5, 850.0);
    let p = plan(
        vec![fixed("S", pa), fixed("T", pb)],
        &[],
        vec![orifice("O", 0, 1, cd, c(area))],
        1e-3,
        1e-2,
    );
    let o = run(&p);
    let q = cd * area * (2.0 / rho * (pa - pb)).sqrt();
    for &v in o.sig("q_O") {
        assert!((v - q).abs() <= 2e-16 * q, "{v} vs {q}");
    }
}

#[test]
fn flow_source_fills_a_volume() {
    let (v, beta, q) = (1e-4, 1e9, 1e-6);
    let p = plan(
        vec![fixed("T", 0.0), vol("V", v, 0.0, beta)],
        &[],
        vec![comp(
            "Q",
            "flow-source",
            &[("a", 0), ("b", 1)],
            &[],
            &[("q", c(q))],
        )],
        1e-4,
        0.05,
    );
    let o = run(&p);
    for (k, &pv) in o.sig("p_V").iter().enumerate() {
        let exact = beta * q * o.t[k] / v;
        assert!(
            (pv - exact).abs() <= 1e-12 * 5e5,
            "t {}: {pv} vs {exact}",
            o.t[k]
        );
    }
}

#[test]
fn laminar_rc_discharge() {
    let (v, beta, g, p0) = (1e-4, 1e9, 1e-12, 1e7);
    let tau = v / (beta * g);
    let p = plan(
        vec![vol("V", v, p0, beta), fixed("T", 0.0)],
        &[],
        vec![laminar("L", 0, 1, g)],
        1e-5,
        0.3,
    );
    let o = run(&p);
    assert!((tau - 0.1).abs() < 1e-15);
    let mut worst = 0.0f64;
    for (k, &pv) in o.sig("p_V").iter().enumerate() {
        let exact = p0 * (-o.t[k] / tau).exp();
        worst = worst.max((pv - exact).abs() / p0);
    }
    eprintln!("RC discharge: worst error {worst:.2e} of p0");
    assert!(worst < 1e-12);
    // the line's flow is g·p
    let q = o.last("q_L");
    assert!((q - g * o.last("p_V")).abs() <= 1e-15 * q.abs());
}

#[test]
fn two_coupled_algebraic_nodes_against_a_hand_solve() {
    // S — O1 — N1 — O2 — N2 — O3 — T and a leak g from N1 to T: N1 and N2 are solved together
    let (ps, rho) = (10e6, 850.0f64);
    let (a1, a2, a3, cd, g) = (2e-6, 1e-6, 3e-6, 0.61, 4e-13);
    let area = Table::new(vec![0.0, 0.01], vec![a1 * 0.2, a1]).unwrap();
    let p = plan(
        vec![fixed("S", ps), alg("N1"), alg("N2"), fixed("T", 0.0)],
        &[],
        vec![
            orifice("O1", 0, 1, cd, Signal::Table(area.clone())),
            orifice("O2", 1, 2, cd, c(a2)),
            orifice("O3", 2, 3, cd, c(a3)),
            laminar("L", 1, 3, g),
        ],
        1e-3,
        0.02,
    );
    let o = run(&p);
    assert_eq!(o.net.alg.len(), 2);
    let k = |a: f64| cd * a * (2.0 / rho).sqrt();
    for (i, &t) in o.t.iter().enumerate() {
        let k1 = k(area.eval(t));
        // by hand: q23 = k23·sqrt(p1) with 1/k23² = 1/k2² + 1/k3²; p1 solves
        // k1·sqrt(ps − p1) = g·p1 + k23·sqrt(p1), by bisection to the last bit
        let k23 = 1.0 / (1.0 / k(a2).powi(2) + 1.0 / k(a3).powi(2)).sqrt();
        let f = |p1: f64| k1 * (ps - p1).sqrt() - g * p1 - k23 * p1.sqrt();
        let (mut lo, mut hi) = (0.0, ps);
        for _ in 0..200 {
            let m = 0.5 * (lo + hi);
            if f(m) > 0.0 {
                lo = m
            } else {
                hi = m
            }
        }
        let p1 = 0.5 * (lo + hi);
        let q23 = k23 * p1.sqrt();
        let p2 = (q23 / k(a3)).powi(2);
        let (n1, n2) = (o.sig("p_N1")[i], o.sig("p_N2")[i]);
        assert!((n1 - p1).abs() <= 1e-12 * ps, "t {t}: p1 {n1} vs {p1}");
        assert!((n2 - p2).abs() <= 1e-12 * ps, "t {t}: p2 {n2} vs {p2}");
        // mass balance at N1 to rounding
        let (q1, q2, ql) = (o.sig("q_O1")[i], o.sig("q_O2")[i], o.sig("q_L")[i]);
        assert!((q1 - q2 - ql).abs() <= 1e-14 * q1.abs());
    }
}

#[test]
fn cylinder_drives_a_mass_spring_damper() {
    // both chambers on fixed pressures: a step force aa·pA on m, b, k
    let (pa, area, m, b, k) = (5e6, 1e-4, 2.0, 60.0, 2e4);
    let f = pa * area;
    let p = plan(
        vec![fixed("A", pa), fixed("B", 0.0)],
        &["rod"],
        vec![cylinder("C", 0, 1, 0, area, 1e-5), mass("M", 0, m, b, k)],
        1e-5,
        0.2,
    );
    let o = run(&p);
    let wn = (k / m).sqrt();
    let zeta = b / (2.0 * (k * m).sqrt());
    let wd = wn * (1.0 - zeta * zeta).sqrt();
    let mut worst = 0.0f64;
    for (i, &t) in o.t.iter().enumerate() {
        let e = (-zeta * wn * t).exp();
        let x = f / k * (1.0 - e * ((wd * t).cos() + zeta * wn / wd * (wd * t).sin()));
        worst = worst.max((o.sig("x_rod")[i] - x).abs());
    }
    eprintln!(
        "mass-spring-damper: worst |x error| {worst:.2e} m of {:.2e}",
        f / k
    );
    assert!(worst < 1e-10 * f / k);
}

fn servo_valve(name: &str, ports: [usize; 4], u: f64, extra: &[(&str, f64)]) -> CompSpec {
    let mut num = vec![
        ("kv", 1.33e-5),
        ("cd", 0.6),
        ("w", 5.2e-3),
        ("lap", 0.0),
        ("g_leak", 0.0),
        ("tau", 0.0),
        ("wn", 0.0),
        ("zeta", 0.7),
        ("xv_max", f64::INFINITY),
        ("u_max", f64::INFINITY),
    ];
    for (k, v) in extra {
        num.iter_mut().find(|(n, _)| n == k).unwrap().1 = *v;
    }
    comp(
        name,
        "servo-valve",
        &[
            ("P", ports[0]),
            ("T", ports[1]),
            ("A", ports[2]),
            ("B", ports[3]),
        ],
        &num,
        &[("command", c(u))],
    )
}

#[test]
fn servo_valve_and_cylinder_reach_the_no_load_velocity() {
    // zero load: pA = pB = ps/2, v = cd·w·xv·sqrt(ps/ρ)/A
    let (ps, rho, area, u) = (12e6, 850.0, 4.812e-4, 0.5);
    let xv = 1.33e-5 * u;
    let p = plan(
        vec![
            fixed("P", ps),
            fixed("T", 0.0),
            vol("A", 0.0, ps / 2.0, 1.8e9),
            vol("B", 0.0, ps / 2.0, 1.8e9),
        ],
        &["rod"],
        vec![
            servo_valve("V", [0, 1, 2, 3], u, &[]),
            cylinder("C", 2, 3, 0, area, 3.1e-5),
            mass("M", 0, 10.0, 0.0, 0.0),
        ],
        1e-5,
        4.0,
    );
    // the chambers' pressure sum relaxes slowly (about 6 1/s): 4 s is 24 time constants
    let mut p = p;
    p.sim.save_every = 100;
    let o = run(&p);
    let v = 0.6 * 5.2e-3 * xv * (ps / rho).sqrt() / area;
    let got = o.last("v_rod");
    eprintln!("no-load velocity {got:.9e} vs {v:.9e}");
    assert!((got - v).abs() < 1e-8 * v, "{got} vs {v}");
    assert!((o.last("p_A") - ps / 2.0).abs() < 1e-6 * ps);
    assert!((o.last("q_V_A") - area * v).abs() < 1e-9 * area * v);
    assert_eq!(o.last("xv_V"), xv);
}

/// hydcyl / hydcyl4 as networks: pump flow source, leakage C2, per cylinder an orifice, a line
/// (the junction eliminated in closed form) and a chamber with its spring piston.
fn circuit_network(cfg: &CircuitConfig) -> Plan {
    let mut nodes = vec![fixed("T", 0.0), alg("P")];
    let mut comps = vec![
        comp(
            "pump",
            "flow-source",
            &[("a", 0), ("b", 1)],
            &[],
            &[("q", Signal::Table(cfg.flow.clone()))],
        ),
        laminar("leak", 1, 0, cfg.c2),
    ];
    for (i, cy) in cfg.cylinders.iter().enumerate() {
        let (m, c3) = (nodes.len(), nodes.len() + 1);
        nodes.push(alg(&format!("M{i}")));
        nodes.push(vol(&format!("C{i}"), cy.v30, cy.p3_0, cy.beta));
        comps.push(orifice(
            &format!("O{i}"),
            1,
            m,
            cy.cd,
            Signal::Table(cy.area.clone()),
        ));
        comps.push(laminar(&format!("L{i}"), m, c3, cy.c1));
        comps.push(comp(
            &format!("S{i}"),
            "spring-piston",
            &[("p", c3)],
            &[("ac", cy.ac), ("k", cy.k), ("v0", 0.0)],
            &[],
        ));
    }
    let mut p = plan(nodes, &[], comps, cfg.sim.dt, cfg.sim.t_end);
    p.fluid.rho = cfg.cylinders[0].rho;
    p.sim.save_every = cfg.sim.save_every;
    p
}

#[test]
fn the_circuit_as_a_network_reproduces_the_circuit() {
    for (name, cfg) in [
        ("hydcyl", CircuitConfig::default()),
        ("hydcyl4", CircuitConfig::hydcyl4()),
    ] {
        let o = run(&circuit_network(&cfg));
        assert_eq!(o.net.eliminated().len(), cfg.cylinders.len(), "{name}");
        let reference = circuit::simulate(&cfg, &AtomicBool::new(false));
        assert_eq!(reference.status, 0);
        let n = cfg.cylinders.len();
        let scale = reference.scalar[1]
            .iter()
            .fold(0.0f64, |a, &b| a.max(b.abs()));
        let mut worst = 0.0f64;
        for k in 0..reference.n_saved {
            worst = worst.max((o.sig("p_P")[k] - reference.scalar[1][k]).abs());
            for i in 0..n {
                let p3 = reference.cylinder[1][k * n + i];
                let p2 = reference.cylinder[0][k * n + i];
                let q = reference.cylinder[4][k * n + i];
                worst = worst.max((o.sig(&format!("p_C{i}"))[k] - p3).abs());
                worst = worst.max((o.sig(&format!("p_M{i}"))[k] - p2).abs());
                let qn = o.sig(&format!("q_O{i}"))[k];
                assert!((qn - q).abs() <= 1e-9 * 0.005, "{name} q{i} {qn} vs {q}");
            }
        }
        eprintln!(
            "{name}: network vs circuit, worst pressure difference {:.2e} of {scale:.3e} Pa",
            worst / scale
        );
        assert!(worst <= 1e-10 * scale, "{name}: {}", worst / scale);
    }
}

#[test]
fn refusals_are_one_line() {
    // an algebraic node joined only to flow sources
    let p = plan(
        vec![fixed("T", 0.0), alg("N")],
        &[],
        vec![
            comp(
                "Q1",
                "flow-source",
                &[("a", 0), ("b", 1)],
                &[],
                &[("q", c(1e-4))],
            ),
            comp(
                "Q2",
                "flow-source",
                &[("a", 1), ("b", 0)],
                &[],
                &[("q", c(1e-4))],
            ),
        ],
        1e-3,
        0.01,
    );
    let e = Network::new(&p).err().unwrap();
    assert!(e.contains("node N") && e.contains("unique"), "{e}");
    assert!(!e.contains('\n'));
    // two algebraic nodes joined to each other by a line, but to nothing of known pressure
    let p = plan(
        vec![fixed("T", 0.0), alg("N1"), alg("N2")],
        &[],
        vec![
            comp(
                "Q1",
                "flow-source",
                &[("a", 0), ("b", 1)],
                &[],
                &[("q", c(1e-4))],
            ),
            laminar("L", 1, 2, 1e-12),
            comp(
                "Q2",
                "flow-source",
                &[("a", 2), ("b", 0)],
                &[],
                &[("q", c(1e-4))],
            ),
        ],
        1e-3,
        0.01,
    );
    assert!(Network::new(&p).err().unwrap().contains("unique"));
    // an unknown type, a missing parameter, an unjoined port
    let mut p = plan(
        vec![fixed("T", 0.0)],
        &[],
        vec![laminar("L", 0, 0, 1.0)],
        1e-3,
        0.01,
    );
    p.comps[0].kind = "lamminar".into();
    assert!(Network::new(&p).err().unwrap().contains("laminar"));
    p.comps[0].kind = "laminar".into();
    p.comps[0].num.clear();
    assert!(Network::new(&p).err().unwrap().contains("network.L.g"));
    p.comps[0].num.push(("g".into(), 1.0));
    p.comps[0].ports.pop();
    assert!(Network::new(&p).err().unwrap().contains("port b"));
    // a table breakpoint off the grid
    let p = plan(
        vec![fixed("S", 1e6), fixed("T", 0.0)],
        &[],
        vec![orifice(
            "O",
            0,
            1,
            0.6,
            Signal::Table(Table::new(vec![0.0, 0.00105], vec![0.0, 1.0]).unwrap()),
        )],
        1e-3,
        0.01,
    );
    assert!(Network::new(&p).err().unwrap().contains("grid"));
}

#[test]
fn the_closed_form_node_equals_the_newton_solve() {
    // hydcyl's pump node (flow source, leakage, one valve-and-line branch) is solved in closed
    // form; the general Newton iteration on the same network must give the same run
    let p = circuit_network(&CircuitConfig::default());
    let net = Network::new(&p).unwrap();
    assert_eq!(net.closed_form(), vec!["P".to_string()]);
    let mut general = Network::new(&p).unwrap();
    general.solve_generally();
    assert!(general.closed_form().is_empty());
    let cancel = AtomicBool::new(false);
    let (_, a, ea) = net.run_one(&cancel);
    let (_, b, eb) = general.run_one(&cancel);
    assert_eq!((ea.status, eb.status), (0, 0));
    let nt = a.len() / net.signals.len();
    for (s, name) in net.signals.iter().enumerate() {
        let (x, y) = (&a[s * nt..(s + 1) * nt], &b[s * nt..(s + 1) * nt]);
        let scale = y.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
        let err = x
            .iter()
            .zip(y)
            .fold(0.0f64, |m, (u, v)| m.max((u - v).abs()));
        assert!(err <= 1e-12 * scale, "{name}: {:.2e} of scale", err / scale);
    }
    // four branches at the pump node: Newton
    let four = Network::new(&circuit_network(&CircuitConfig::hydcyl4())).unwrap();
    assert!(four.closed_form().is_empty());
}
