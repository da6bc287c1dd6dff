//! Networks: a hydraulic system assembled from components joined at named nodes (docs:
//! "Build your own system"), compiled once from a [`Plan`] and evaluated over lanes of runs.
//!
//! Nodes: a *volume* node's pressure is a state, C·p' = Σ q_in with C = V/βe + Σ compliances
//! (the volumes components bring included, and their motion-driven volume change counted as a
//! flow); an *algebraic* node (no compliance at all) solves Σ q_in(p) = 0 at every evaluation
//! (`model::node`, several coupled ones by Newton on the small system); a *fixed* node follows
//! its pressure signal. An algebraic node joined only to an orifice and a laminar line is
//! eliminated in closed form ([`components::Branch`]).
//!
//! Parameters live in one flat row per run (nodes' volume, p0, βe; the fluid; each component's
//! numeric parameters then its signal constants), so a batch varies a key by writing one number.

pub mod components;
pub mod plan;
mod rhs;
pub mod run;

pub use plan::*;
pub use rhs::Work;

use crate::common::table::off_grid;
use crate::lanes::V;
use components::{AnyComp, Branch, Inst, REGISTRY};

/// The far side of a flow that leaves the network (a leakage to nowhere, a volume change).
pub const GROUND: usize = usize::MAX;
const NONE: usize = usize::MAX;

/// Where a component's flows go: q from `from` to `to` (either may be [`GROUND`]), and its
/// derivatives by the two pressures.
pub trait Edges<const L: usize> {
    fn edge(&mut self, from: usize, to: usize, q: V<L>, dq_from: V<L>, dq_to: V<L>);
}

/// The fluid's values for one evaluation, with the products every orifice uses.
#[derive(Clone, Copy, Debug)]
pub struct FluidL<const L: usize> {
    pub beta_e: V<L>,
    pub rho: V<L>,
    pub p_ref: V<L>,
    pub inv_rho: V<L>,
    pub sqrt_two_rho: V<L>,
}

/// What a component sees during one evaluation.
pub struct Cx<'a, const L: usize> {
    pub t: f64,
    /// the tables' left limits (the last stage of a step ending at a step of a table)
    pub left: bool,
    pub x: &'a [V<L>],
    /// every hydraulic node's pressure
    pub p: &'a [V<L>],
    /// every mechanical node's position and velocity
    pub mx: &'a [V<L>],
    pub mv: &'a [V<L>],
    pub aux: &'a [V<L>],
    pub prm: &'a [V<L>],
    pub fluid: FluidL<L>,
}

/// A component over `L` lanes. Every method has a do-nothing default; the passes run in the
/// order below, each over every component.
pub trait Component<const L: usize> {
    /// Its states' initial values.
    fn init(&self, _prm: &[V<L>], _x: &mut [V<L>]) {}
    /// Positions and velocities of the mechanical nodes it carries.
    fn kinematics(&self, _prm: &[V<L>], _x: &[V<L>], _mx: &mut [V<L>], _mv: &mut [V<L>]) {}
    /// Values the flows need that do not depend on the algebraic pressures (a spool position).
    fn prepare(&self, _cx: &Cx<L>, _aux: &mut [V<L>]) {}
    /// Its flows (called also while the algebraic nodes are solved).
    fn flows<E: Edges<L>>(&self, _cx: &Cx<L>, _e: &mut E) {}
    /// A pressure it fixes once the algebraic nodes are known (an eliminated node).
    fn settle(&self, _cx: &Cx<L>) -> Option<(usize, V<L>)> {
        None
    }
    /// The volume and compliance it brings to its nodes; the smallest chamber volume.
    fn capacity(&self, _cx: &Cx<L>, _vol: &mut [V<L>], _compl: &mut [V<L>], _vmin: &mut V<L>) {}
    /// Forces on mechanical nodes; its own states' derivatives.
    fn forces(&self, _cx: &Cx<L>, _force: &mut [V<L>], _dx: &mut [V<L>]) {}
    /// The derivatives of the bodies it carries, from the forces on their nodes.
    fn mech(&self, _cx: &Cx<L>, _force: &[V<L>], _dx: &mut [V<L>]) {}
    /// Its recorded signals ([`components::Info::signals`]).
    fn record(&self, _cx: &Cx<L>, _out: &mut [V<L>]) {}
}

/// What a node is once the network is compiled.
#[derive(Clone, Debug)]
pub enum Role {
    /// its pressure is state `.0`
    State(usize),
    /// algebraic node number `.0`
    Algebraic(usize),
    Fixed(Signal),
    /// an orifice–line junction solved in closed form
    Eliminated,
}

/// A parameter whose zero, finite or positive character fixes the compiled structure: a run
/// must keep the base's.
#[derive(Clone, Copy, Debug)]
enum Keep {
    Positive,
    Finite,
    /// the value itself (a line's segment count)
    Equal,
}

/// A compiled network.
pub struct Network {
    pub sim: NetSim,
    pub node_names: Vec<String>,
    pub roles: Vec<Role>,
    pub mech_names: Vec<String>,
    pub comp_names: Vec<String>,
    pub(crate) comps: Vec<AnyComp>,
    /// each component's first recorded signal (after the nodes' and bodies')
    sig_off: Vec<usize>,
    pub states: Vec<String>,
    pub n_aux: usize,
    /// the base parameter row
    pub base: Vec<f64>,
    /// key → row index (`network.C.P`, `node.N.volume`, `fluid.rho`)
    keys: Vec<(String, usize)>,
    /// keys a batch cannot vary here, and why
    fixed_keys: Vec<(String, String)>,
    /// algebraic nodes (node indices), node → algebraic index
    pub alg: Vec<usize>,
    alg_index: Vec<usize>,
    /// components whose flows reach an algebraic node
    alg_comps: Vec<usize>,
    settle_comps: Vec<usize>,
    pub signals: Vec<String>,
    /// (node, state) of the volume nodes
    volume_nodes: Vec<(usize, usize)>,
    keep: Vec<(usize, Keep, String)>,
    /// nodes that must keep a compliance (index of their volume in the row; no component brings one)
    bare_volume: Vec<usize>,
    /// the components' tables and sines with their row slots: evaluated once per evaluation
    /// into the lanes' row, so a component reads every signal as a constant
    shared: Vec<(usize, Signal)>,
    /// the one algebraic node solved in closed form, when its flows allow it
    closed: Option<Closed>,
}

/// One algebraic node whose flows are flow sources, laminar lines to known pressures and one
/// orifice–line branch: Σ q_in = 0 is the branch's own quadratic (`model::valve::branch_flow`
/// with the lines' resistance added), solved in closed form as the pump circuit does.
#[derive(Clone, Debug)]
struct Closed {
    node: usize,
    /// the flow sources and laminar lines (linear in the node's pressure)
    linear: Vec<usize>,
    branch: usize,
}

/// Row layout: node i's volume, p0, βe at 3i..3i+3, then the fluid's βe, ρ, p_ref.
const NODE_PRM: usize = 3;

fn err_key<T>(msg: String) -> Result<T, String> {
    Err(msg)
}

impl Network {
    pub fn new(plan: &Plan) -> Result<Self, String> {
        let s = &plan.sim;
        let pos = |k: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{k} = {v}: must be a finite number > 0"))
            }
        };
        pos("sim.dt", s.dt)?;
        pos("sim.t_end", s.t_end)?;
        if s.save_every == 0 {
            return err_key("sim.save_every = 0: must be an integer >= 1".into());
        }
        let n = s.t_end / s.dt;
        if (n - n.round()).abs() > 1e-6 * n.max(1.0) || n.round() < 1.0 {
            return err_key(format!(
                "sim.t_end = {} is not a multiple of sim.dt = {}",
                s.t_end, s.dt
            ));
        }
        if n > 1e10 {
            return err_key(format!("sim.t_end / sim.dt = {n:e} steps: too many"));
        }
        let f = &plan.fluid;
        pos("fluid.rho", f.rho)?;
        pos("fluid.beta_e", f.beta_e)?;
        let nn = plan.nodes.len();
        let nm = plan.mech.len();
        // signals on the grid
        let snap = |sig: &Signal, key: &str| -> Result<Signal, String> {
            if !sig.finite() {
                return err_key(format!("{key}: holds a non-finite number"));
            }
            let mut sig = sig.clone();
            if let Signal::Table(tb) = &mut sig {
                if let Some(t) = off_grid(tb.breakpoints(s.t_end), s.dt) {
                    return err_key(format!(
                        "{key}: breakpoint t = {t} is not on the time grid i·dt (dt = {}); move it or change sim.dt",
                        s.dt
                    ));
                }
                tb.snap_to_grid(s.dt, s.t_end);
            }
            Ok(sig)
        };
        // the row: nodes, fluid, components
        let mut base = Vec::new();
        let mut keys = Vec::new();
        let mut fixed_keys = Vec::new();
        let mut shared = Vec::new();
        for (i, nd) in plan.nodes.iter().enumerate() {
            // a fixed node starts at its pressure (what a line's inner nodes start from)
            let p0 = match (&nd.kind, &nd.pressure) {
                (NodeKind::Fixed, Some(sig)) => sig.at(0.0, false),
                _ => nd.p0,
            };
            for (j, (what, v)) in [("volume", nd.volume), ("p0", p0), ("beta_e", nd.beta_e)]
                .into_iter()
                .enumerate()
            {
                keys.push((format!("node.{}.{what}", nd.name), NODE_PRM * i + j));
                base.push(v);
            }
            if nd.kind != NodeKind::Fixed {
                if !(nd.volume.is_finite() && nd.volume >= 0.0) {
                    return err_key(format!(
                        "node.{}.volume = {}: must be a finite number >= 0",
                        nd.name, nd.volume
                    ));
                }
                pos(&format!("node.{}.beta_e", nd.name), nd.beta_e)?;
                if !nd.p0.is_finite() {
                    return err_key(format!("node.{}.p0 = {}: must be finite", nd.name, nd.p0));
                }
            }
        }
        for (j, (what, v)) in [("beta_e", f.beta_e), ("rho", f.rho), ("p_ref", f.p_ref)]
            .into_iter()
            .enumerate()
        {
            keys.push((format!("fluid.{what}"), NODE_PRM * nn + j));
            base.push(v);
        }
        // resolve each component against its type
        struct Resolved<'p> {
            spec: &'p CompSpec,
            def: &'static components::Def,
            h: Vec<usize>,
            m: Vec<usize>,
            k: usize,
            num: Vec<f64>,
            sig: Vec<Signal>,
        }
        let mut res = Vec::new();
        for c in &plan.comps {
            let def = REGISTRY.iter().find(|d| d.name == c.kind).ok_or_else(|| {
                let names: Vec<&str> = REGISTRY.iter().map(|d| d.name).collect();
                format!(
                    "network.{}: type {:?} is not a component type ({})",
                    c.name,
                    c.kind,
                    names.join(", ")
                )
            })?;
            let port = |p: &str, limit: usize, what: &str| -> Result<usize, String> {
                let (_, v) = c.ports.iter().find(|(n, _)| n == p).ok_or_else(|| {
                    format!("network.{}.ports: port {p} is not joined to a node", c.name)
                })?;
                if *v >= limit {
                    return err_key(format!(
                        "network.{}.ports.{p} = {v}: no {what} node {v} (there are {limit})",
                        c.name
                    ));
                }
                Ok(*v)
            };
            for (p, _) in &c.ports {
                if !def.hports.contains(&p.as_str()) && !def.mports.contains(&p.as_str()) {
                    return err_key(format!(
                        "network.{}.ports: {} has no port {p} (its ports: {})",
                        c.name,
                        def.name,
                        [def.hports, def.mports].concat().join(", ")
                    ));
                }
            }
            let h = def
                .hports
                .iter()
                .map(|p| port(p, nn, "hydraulic"))
                .collect::<Result<Vec<_>, _>>()?;
            let m = def
                .mports
                .iter()
                .map(|p| port(p, nm, "mechanical"))
                .collect::<Result<Vec<_>, _>>()?;
            for (p, _) in &c.num {
                if !def.num.contains(&p.as_str()) {
                    return err_key(format!(
                        "network.{}.{p}: {} has no numeric parameter {p} (it has: {})",
                        c.name,
                        def.name,
                        def.num.join(", ")
                    ));
                }
            }
            for (p, _) in &c.sig {
                if !def.sig.contains(&p.as_str()) {
                    return err_key(format!(
                        "network.{}.{p}: {} has no signal parameter {p} (it has: {})",
                        c.name,
                        def.name,
                        if def.sig.is_empty() {
                            "none".to_string()
                        } else {
                            def.sig.join(", ")
                        }
                    ));
                }
            }
            let k = base.len();
            let mut num = Vec::new();
            for p in def.num {
                let (_, v) = c.num.iter().find(|(n, _)| n == p).ok_or_else(|| {
                    format!("network.{}.{p}: missing (every parameter is given)", c.name)
                })?;
                if v.is_nan() {
                    return err_key(format!("network.{}.{p} = NaN: must be a number", c.name));
                }
                keys.push((format!("network.{}.{p}", c.name), base.len()));
                base.push(*v);
                num.push(*v);
            }
            let mut sig = Vec::new();
            for p in def.sig {
                let (_, v) = c.sig.iter().find(|(n, _)| n == p).ok_or_else(|| {
                    format!("network.{}.{p}: missing (every parameter is given)", c.name)
                })?;
                let v = snap(v, &format!("network.{}.{p}", c.name))?;
                let key = format!("network.{}.{p}", c.name);
                match &v {
                    Signal::Const(x) => {
                        keys.push((key, base.len()));
                        base.push(*x);
                    }
                    _ => {
                        shared.push((base.len(), v.clone()));
                        fixed_keys.push((
                            key,
                            "a table or a sine here; only a constant can be varied by a batch"
                                .into(),
                        ));
                        base.push(f64::NAN);
                    }
                }
                sig.push(v);
            }
            res.push(Resolved {
                spec: c,
                def,
                h,
                m,
                k,
                num,
                sig,
            });
        }
        // joins per node: (component, port position)
        let mut joins: Vec<Vec<(usize, usize)>> = vec![Vec::new(); nn];
        for (ci, r) in res.iter().enumerate() {
            for (pi, &n) in r.h.iter().enumerate() {
                joins[n].push((ci, pi));
            }
        }
        // orifice–line junctions eliminated in closed form
        let mut eliminated = vec![false; nn];
        let mut branch_of: Vec<Option<(usize, usize)>> = vec![None; res.len()]; // orifice → (laminar, node)
        let mut absorbed = vec![false; res.len()];
        for (n, js) in joins.iter().enumerate() {
            let nd = &plan.nodes[n];
            if nd.kind == NodeKind::Fixed || nd.volume != 0.0 || js.len() != 2 {
                continue;
            }
            let kind = |j: &(usize, usize)| res[j.0].def.name;
            let (o, l) = match (kind(&js[0]), kind(&js[1])) {
                ("orifice", "laminar") => (js[0], js[1]),
                ("laminar", "orifice") => (js[1], js[0]),
                _ => continue,
            };
            if o.0 == l.0 || res[o.0].h[0] == res[o.0].h[1] || res[l.0].h[0] == res[l.0].h[1] {
                continue;
            }
            // p_lam = 0 (branch_flow has no laminar region), g > 0, neither already taken
            if res[o.0].num[1] != 0.0
                || res[l.0].num[0] <= 0.0
                || absorbed[o.0]
                || absorbed[l.0]
                || branch_of[o.0].is_some()
                || branch_of[l.0].is_some()
            {
                continue;
            }
            eliminated[n] = true;
            branch_of[o.0] = Some((l.0, n));
            absorbed[l.0] = true;
        }
        // build the components
        let mut states = Vec::new();
        let mut n_aux = 0;
        let mut comps: Vec<AnyComp> = Vec::new();
        // each built component's type, and its first numeric parameter's base value
        let mut kinds: Vec<(&str, f64)> = Vec::new();
        let mut comp_names = Vec::new();
        let mut infos = Vec::new();
        let mut keep = Vec::new();
        for (ci, r) in res.iter().enumerate() {
            if absorbed[ci] {
                continue;
            }
            let mut inst = Inst {
                name: &r.spec.name,
                h: r.h.clone(),
                m: r.m.clone(),
                k: r.k,
                num: &r.num,
                sig: &r.sig,
                states: &mut states,
                n_aux: &mut n_aux,
            };
            if let Some((li, mid)) = branch_of[ci] {
                let lam = &res[li];
                let u = if r.h[0] == mid { r.h[1] } else { r.h[0] };
                let d = if lam.h[0] == mid { lam.h[1] } else { lam.h[0] };
                let b = Branch {
                    u,
                    d,
                    m: mid,
                    k_orifice: r.k,
                    k_line: lam.k,
                    area: inst.sig(0),
                    s_orifice: if r.h[0] == u { 1.0 } else { -1.0 },
                    s_line: if lam.h[0] == mid { 1.0 } else { -1.0 },
                    aux: inst.aux(2),
                    cached: false,
                };
                comps.push(b.into());
                kinds.push(("branch", f64::NAN));
                comp_names.push(format!("{}+{}", r.spec.name, lam.spec.name));
                infos.push(components::Info {
                    flow_nodes: vec![u, d],
                    links: vec![(u, d)],
                    signals: vec![format!("q_{}", r.spec.name), format!("q_{}", lam.spec.name)],
                    ..Default::default()
                });
                keep.push((
                    r.k + 1,
                    Keep::Finite,
                    format!("network.{}.p_lam", r.spec.name),
                ));
                keep.push((
                    lam.k,
                    Keep::Positive,
                    format!("network.{}.g", lam.spec.name),
                ));
                fixed_keys.push((
                    format!("network.{}.p_lam", r.spec.name),
                    format!(
                        "node {} between {} and {} is solved in closed form, which needs p_lam = 0",
                        plan.nodes[mid].name, r.spec.name, lam.spec.name
                    ),
                ));
                continue;
            }
            let (c, info) = (r.def.make)(&mut inst)?;
            // structure-fixing parameters: a run keeps the base's zero / infinite character
            for (j, p) in r.def.num.iter().enumerate() {
                let k = match *p {
                    "tau" | "wn" | "valve_tau" | "g" | "c_leak" | "cil" | "cel" => Keep::Positive,
                    "x_min" | "x_max" => Keep::Finite,
                    "segments" => Keep::Equal,
                    _ => continue,
                };
                keep.push((r.k + j, k, format!("network.{}.{p}", r.spec.name)));
            }
            comps.push(c);
            kinds.push((r.def.name, r.num.first().copied().unwrap_or(f64::NAN)));
            comp_names.push(r.spec.name.clone());
            infos.push(info);
        }
        // classify the nodes
        let mut has_cap = vec![false; nn];
        let mut vanishing = vec![false; nn];
        for info in &infos {
            for &n in &info.cap_nodes {
                has_cap[n] = true;
            }
            for &n in &info.vanishing {
                vanishing[n] = true;
            }
        }
        let mut roles = Vec::with_capacity(nn);
        let mut alg = Vec::new();
        let mut volume_nodes = Vec::new();
        let mut bare_volume = Vec::new();
        for (n, nd) in plan.nodes.iter().enumerate() {
            let role = if nd.kind == NodeKind::Fixed {
                let sig = nd
                    .pressure
                    .as_ref()
                    .ok_or_else(|| format!("node.{}: a fixed node needs a pressure", nd.name))?;
                Role::Fixed(snap(sig, &format!("node.{}.pressure", nd.name))?)
            } else if eliminated[n] {
                Role::Eliminated
            } else if vanishing[n] && !has_cap[n] && nd.volume <= 0.0 {
                return err_key(format!(
                    "node.{}.volume = {}: an accumulator's compliance vanishes below its precharge, so node {} needs a volume > 0 of its own",
                    nd.name, nd.volume, nd.name
                ));
            } else if nd.volume > 0.0 || has_cap[n] {
                let s = states.len();
                states.push(format!("p_{}", nd.name));
                volume_nodes.push((n, s));
                if !has_cap[n] {
                    bare_volume.push(n);
                }
                Role::State(s)
            } else {
                alg.push(n);
                Role::Algebraic(alg.len() - 1)
            };
            roles.push(role);
        }
        // every algebraic node must reach a node of known pressure through pressure-dependent flows
        let ground = nn;
        let mut parent: Vec<usize> = (0..=nn).collect();
        fn find(p: &mut [usize], mut i: usize) -> usize {
            while p[i] != i {
                p[i] = p[p[i]];
                i = p[i];
            }
            i
        }
        for info in &infos {
            for &(a, b) in &info.links {
                let (a, b) = (a.min(ground), b.min(ground));
                let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
                parent[ra] = rb;
            }
        }
        let mut known = vec![false; nn + 1];
        known[find(&mut parent, ground)] = true;
        for (n, r) in roles.iter().enumerate() {
            if matches!(r, Role::State(_) | Role::Fixed(_)) {
                let root = find(&mut parent, n);
                known[root] = true;
            }
        }
        for &n in &alg {
            if !known[find(&mut parent, n)] {
                return err_key(format!(
                    "node {}: its pressure has no unique solution: it has no volume and no orifice, line, leakage or valve links it to a node of known pressure (only flow sources); give it a volume or such a path",
                    plan.nodes[n].name
                ));
            }
        }
        // mechanical nodes: each carried by exactly one body
        let mut owner: Vec<Option<usize>> = vec![None; nm];
        for (ci, info) in infos.iter().enumerate() {
            for &m in &info.owns {
                if let Some(o) = owner[m] {
                    return err_key(format!(
                        "mechanical node {}: carried by both {} and {} (one mass or rod per node)",
                        plan.mech[m].name, comp_names[o], comp_names[ci]
                    ));
                }
                owner[m] = Some(ci);
            }
        }
        if let Some(m) = owner.iter().position(|o| o.is_none()) {
            return err_key(format!(
                "mechanical node {}: no mass or rod carries it (add a mass with body = \"{}\")",
                plan.mech[m].name, plan.mech[m].name
            ));
        }
        let mut alg_index = vec![NONE; nn];
        for (j, &n) in alg.iter().enumerate() {
            alg_index[n] = j;
        }
        let alg_comps: Vec<usize> = infos
            .iter()
            .enumerate()
            .filter(|(_, i)| i.flow_nodes.iter().any(|&n| alg_index[n] != NONE))
            .map(|(c, _)| c)
            .collect();
        let closed = closed_form(&alg, &alg_comps, &kinds, &infos);
        if let Some(c) = &closed {
            if let AnyComp::Branch(b) = &mut comps[c.branch] {
                b.cached = true;
            }
        }
        let settle_comps = comp_names
            .iter()
            .enumerate()
            .filter(|(_, n)| n.contains('+'))
            .map(|(c, _)| c)
            .collect();
        // signals: node pressures, bodies, then each component's own
        let mut signals: Vec<String> = plan.nodes.iter().map(|n| format!("p_{}", n.name)).collect();
        for m in &plan.mech {
            let (x, v) = match m.kind {
                MechKind::Translation => ("x", "v"),
                MechKind::Rotation => ("theta", "omega"),
            };
            signals.push(format!("{x}_{}", m.name));
            signals.push(format!("{v}_{}", m.name));
        }
        let mut sig_off = Vec::new();
        for info in &infos {
            sig_off.push(signals.len());
            signals.extend(info.signals.iter().cloned());
        }
        let mut seen = std::collections::HashSet::new();
        for s in &signals {
            if !seen.insert(s) {
                return err_key(format!(
                    "signal {s} is named twice (a component's signal and a node's share a name): rename one"
                ));
            }
        }
        Ok(Self {
            sim: *s,
            node_names: plan.nodes.iter().map(|n| n.name.clone()).collect(),
            roles,
            mech_names: plan.mech.iter().map(|m| m.name.clone()).collect(),
            comp_names,
            comps,
            sig_off,
            states,
            n_aux,
            base,
            keys,
            fixed_keys,
            alg,
            alg_index,
            alg_comps,
            settle_comps,
            signals,
            volume_nodes,
            keep,
            bare_volume,
            shared,
            closed,
        })
    }

    /// Solves every algebraic node by the general Newton iteration, none in closed form (the
    /// tests hold the two equal).
    pub fn solve_generally(&mut self) {
        if let Some(c) = self.closed.take() {
            if let AnyComp::Branch(b) = &mut self.comps[c.branch] {
                b.cached = false;
            }
        }
    }

    /// The algebraic nodes solved in closed form.
    pub fn closed_form(&self) -> Vec<String> {
        self.closed
            .iter()
            .map(|c| self.node_names[c.node].clone())
            .collect()
    }

    pub fn comps_len(&self) -> usize {
        self.comps.len()
    }

    pub fn n_nodes(&self) -> usize {
        self.node_names.len()
    }

    /// The nodes solved in closed form.
    pub fn eliminated(&self) -> Vec<String> {
        self.roles
            .iter()
            .zip(&self.node_names)
            .filter(|(r, _)| matches!(r, Role::Eliminated))
            .map(|(_, n)| n.clone())
            .collect()
    }

    /// The row index of a batch key.
    pub fn key_index(&self, key: &str) -> Result<usize, String> {
        if let Some((_, i)) = self.keys.iter().find(|(k, _)| k == key) {
            return Ok(*i);
        }
        if let Some((_, why)) = self.fixed_keys.iter().find(|(k, _)| k == key) {
            return err_key(format!("{key}: cannot be varied: {why}"));
        }
        err_key(format!(
            "{key}: not a numeric key of this network (network.COMP.PARAM, node.NODE.volume|p0|beta_e, fluid.beta_e|rho|p_ref)"
        ))
    }

    /// Checks a run's row against the compiled structure.
    pub fn check_row(&self, row: &[f64]) -> Result<(), String> {
        let key_of = |i: usize| {
            self.keys
                .iter()
                .find(|(_, j)| *j == i)
                .map(|(k, _)| k.clone())
                .unwrap_or_default()
        };
        for (i, (&v, &b)) in row.iter().zip(&self.base).enumerate() {
            if v.is_nan() && !b.is_nan() {
                return err_key(format!("{} = NaN: must be a number", key_of(i)));
            }
        }
        for &(i, k, ref name) in &self.keep {
            let (v, b) = (row[i], self.base[i]);
            let same = match k {
                Keep::Positive => (v > 0.0) == (b > 0.0),
                Keep::Finite => v.is_finite() == b.is_finite(),
                Keep::Equal => v == b,
            };
            if !same {
                return err_key(format!(
                    "{name} = {v}: the network was built with {name} = {b}, and whether it is {} decides its structure; vary it within that",
                    match k {
                        Keep::Positive => "> 0",
                        Keep::Finite => "finite",
                        Keep::Equal => "this value",
                    }
                ));
            }
        }
        for (n, r) in self.roles.iter().enumerate() {
            let vol = row[NODE_PRM * n];
            let name = &self.node_names[n];
            match r {
                Role::Algebraic(_) | Role::Eliminated if vol != 0.0 => {
                    return err_key(format!(
                        "node.{name}.volume = {vol}: node {name} has no volume in this network (its pressure is solved, not integrated); give it a volume in the scenario to vary it"
                    ))
                }
                Role::State(_) => {
                    if !(vol.is_finite() && vol >= 0.0) || (vol == 0.0 && self.bare_volume.contains(&n)) {
                        return err_key(format!(
                            "node.{name}.volume = {vol}: must be a finite number > 0 (nothing else brings node {name} a compliance)"
                        ));
                    }
                    let beta = row[NODE_PRM * n + 2];
                    if !(beta.is_finite() && beta > 0.0) {
                        return err_key(format!("node.{name}.beta_e = {beta}: must be a finite number > 0"));
                    }
                }
                _ => {}
            }
        }
        let nn = self.n_nodes();
        for (j, what) in ["beta_e", "rho"].iter().enumerate() {
            let v = row[NODE_PRM * nn + j];
            if !(v.is_finite() && v > 0.0) {
                return err_key(format!("fluid.{what} = {v}: must be a finite number > 0"));
            }
        }
        Ok(())
    }

    /// The fluid's values from the row.
    fn fluid<const L: usize>(&self, prm: &[V<L>]) -> FluidL<L> {
        let o = NODE_PRM * self.n_nodes();
        let (beta_e, rho, p_ref) = (prm[o], prm[o + 1], prm[o + 2]);
        FluidL {
            beta_e,
            rho,
            p_ref,
            inv_rho: 1.0 / rho,
            sqrt_two_rho: (2.0 / rho).sqrt(),
        }
    }
}

/// The closed form of [`Closed`] when the one algebraic node's flows allow it: flow sources and
/// laminar lines (at least one with g > 0, which the runs keep) to other nodes, one branch.
fn closed_form(
    alg: &[usize],
    alg_comps: &[usize],
    kinds: &[(&str, f64)],
    infos: &[components::Info],
) -> Option<Closed> {
    let [node] = *alg else { return None };
    let (mut linear, mut branch, mut g_pos) = (Vec::new(), None, false);
    for &ci in alg_comps {
        let f = &infos[ci].flow_nodes;
        if f.len() != 2 || f[0] == f[1] {
            return None;
        }
        match kinds[ci] {
            ("flow-source", _) => linear.push(ci),
            ("laminar", g) => {
                g_pos |= g > 0.0;
                linear.push(ci);
            }
            ("branch", _) if branch.is_none() => branch = Some(ci),
            _ => return None,
        }
    }
    Some(Closed {
        node,
        linear,
        branch: branch.filter(|_| g_pos)?,
    })
}
