//! The circuit's dotted keys, one vocabulary for a run's configuration and a batch's overrides:
//! `sim.t_end`, `sim.dt`, `sim.save_every`, `sim.t_skip`, `sim.method` (text); `pump.c2`,
//! `pump.q_scale`, `pump.flow` (table); `valve.cd`, `valve.rho`, `valve.c1`, `valve.area` (table),
//! set on every cylinder; `cylinder[i].k` (not with a rod), `.ac`, `.v30`, `.beta`, `.cd`, `.rho`,
//! `.c1`, `.p3_0`, `.area` (table), cylinders numbered from 1; `rod.m`, `rod.inertia`,
//! `rod.length`, `rod.g` (a rod key makes the rod).

use super::{CircuitConfig, Cylinder, Rod};
use crate::common::table::Table;
use crate::config::Method;

/// Cylinder fields a key may set.
const CYL_FIELDS: [&str; 8] = ["k", "ac", "v30", "beta", "cd", "rho", "c1", "p3_0"];
const VALVE_FIELDS: [&str; 3] = ["cd", "rho", "c1"];
const ROD_FIELDS: [&str; 4] = ["m", "inertia", "length", "g"];

/// A parsed override key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Key {
    C2,
    QScale,
    /// A valve field on every cylinder (index into [`VALVE_FIELDS`] order: cd, rho, c1).
    Valve(usize),
    /// Cylinder index (zero-based) and field (index into `CYL_FIELDS`).
    Cylinder(usize, usize),
    /// Rod field (m, inertia, length, g).
    Rod(usize),
    TSkip,
}

/// Every key a batch over `cfg` accepts.
pub fn numeric_keys(cfg: &CircuitConfig) -> Vec<String> {
    let rod = cfg.rod.is_some();
    let mut k: Vec<String> = vec!["pump.c2".into(), "pump.q_scale".into()];
    k.extend(VALVE_FIELDS.iter().map(|f| format!("valve.{f}")));
    for i in 1..=cfg.cylinders.len() {
        for f in CYL_FIELDS {
            if !(rod && f == "k") {
                k.push(format!("cylinder[{i}].{f}"));
            }
        }
    }
    if rod {
        k.extend(ROD_FIELDS.iter().map(|f| format!("rod.{f}")));
    }
    k.push("sim.t_skip".into());
    k
}

/// Parses `key` for a batch over `cfg`; the error names the key and lists the allowed ones.
pub fn parse_key(cfg: &CircuitConfig, key: &str) -> Result<Key, String> {
    let unknown = || {
        format!(
            "{key}: not a numeric circuit key; allowed: {}",
            numeric_keys(cfg).join(", ")
        )
    };
    let (head, field) = key.rsplit_once('.').ok_or_else(unknown)?;
    let pos = |list: &[&str]| list.iter().position(|f| *f == field);
    match head {
        "pump" => match field {
            "c2" => Ok(Key::C2),
            "q_scale" => Ok(Key::QScale),
            _ => Err(unknown()),
        },
        "valve" => pos(&VALVE_FIELDS).map(Key::Valve).ok_or_else(unknown),
        "rod" if cfg.rod.is_some() => pos(&ROD_FIELDS).map(Key::Rod).ok_or_else(unknown),
        "sim" if field == "t_skip" => Ok(Key::TSkip),
        _ => {
            let i = head
                .strip_prefix("cylinder[")
                .and_then(|s| s.strip_suffix(']'))
                .and_then(|s| s.parse::<usize>().ok())
                .filter(|i| (1..=cfg.cylinders.len()).contains(i))
                .ok_or_else(unknown)?;
            let f = pos(&CYL_FIELDS).ok_or_else(unknown)?;
            if cfg.rod.is_some() && field == "k" {
                return Err(format!(
                    "{key}: not used with a rod (the pistons drive the rod directly, no spring)"
                ));
            }
            Ok(Key::Cylinder(i - 1, f))
        }
    }
}

/// Sets one parsed key on `cfg` (validation of the result is [`CircuitConfig::validate`]'s).
pub fn apply(cfg: &mut CircuitConfig, key: Key, v: f64) -> Result<(), String> {
    match key {
        Key::C2 => cfg.c2 = v,
        Key::QScale => {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("pump.q_scale = {v}: must be a finite number >= 0"));
            }
            cfg.flow.v.iter_mut().for_each(|q| *q *= v);
        }
        Key::Valve(f) => {
            for c in cfg.cylinders.iter_mut() {
                *match f {
                    0 => &mut c.cd,
                    1 => &mut c.rho,
                    _ => &mut c.c1,
                } = v;
            }
        }
        Key::Cylinder(i, f) => {
            let c = &mut cfg.cylinders[i];
            *match f {
                0 => &mut c.k,
                1 => &mut c.ac,
                2 => &mut c.v30,
                3 => &mut c.beta,
                4 => &mut c.cd,
                5 => &mut c.rho,
                6 => &mut c.c1,
                _ => &mut c.p3_0,
            } = v;
        }
        Key::Rod(f) => {
            let r = cfg.rod.as_mut().expect("rod key without a rod");
            *match f {
                0 => &mut r.m,
                1 => &mut r.inertia,
                2 => &mut r.length,
                _ => &mut r.g,
            } = v;
        }
        Key::TSkip => cfg.sim.t_skip = v,
    }
    Ok(())
}

/// The number of the cylinder a `cylinder[i].…` key names (from 1), or None for other keys.
fn cylinder_number(key: &str) -> Option<usize> {
    let (i, _) = key.strip_prefix("cylinder[")?.split_once("].")?;
    i.parse().ok()
}

impl CircuitConfig {
    /// The configuration of flat dotted keys (the servo's convention): numbers, texts
    /// (`sim.method`) and tables (`pump.flow`, `valve.area`, `cylinder[i].area`), each a key and
    /// its value. The cylinders are 1 … the largest number a key names; a `rod.*` key makes the
    /// rod; keys not given keep the `hydcyl` value ([`CircuitConfig::default`]). `valve.*` keys
    /// apply before `cylinder[i].*` ones, tables before numbers (so `pump.q_scale` scales the
    /// given flow). Validation is [`CircuitConfig::validate`]'s.
    pub fn from_keys(
        numbers: &[(String, f64)],
        texts: &[(String, String)],
        tables: &[(String, Table)],
    ) -> Result<Self, String> {
        let named = numbers
            .iter()
            .map(|(k, _)| k)
            .chain(tables.iter().map(|(k, _)| k));
        let n = named.filter_map(|k| cylinder_number(k)).max().unwrap_or(1);
        if n == 0 {
            return Err("cylinder[0]: cylinders are numbered from 1".into());
        }
        let mut cfg = CircuitConfig {
            cylinders: vec![Cylinder::default(); n],
            rod: numbers
                .iter()
                .any(|(k, _)| k.starts_with("rod."))
                .then(Rod::default),
            ..CircuitConfig::default()
        };
        for (k, v) in texts {
            cfg.sim.method = match (k.as_str(), v.as_str()) {
                ("sim.method", "euler") => Method::Euler,
                ("sim.method", "rk4") => Method::Rk4,
                ("sim.method", "implicit") => Method::Implicit,
                ("sim.method", _) => {
                    return Err(format!(
                        "sim.method = {v:?}: must be \"euler\", \"rk4\" or \"implicit\""
                    ))
                }
                _ => return Err(format!("{k}: not a text circuit key; allowed: sim.method")),
            };
        }
        let valve_first = |k: &String| !k.starts_with("valve.");
        let mut tables: Vec<&(String, Table)> = tables.iter().collect();
        tables.sort_by_key(|(k, _)| valve_first(k));
        for (k, t) in tables {
            match (k.as_str(), cylinder_number(k)) {
                ("pump.flow", _) => cfg.flow = t.clone(),
                ("valve.area", _) => cfg.cylinders.iter_mut().for_each(|c| c.area = t.clone()),
                (_, Some(i)) if k.ends_with("].area") => cfg.cylinders[i - 1].area = t.clone(),
                _ => {
                    return Err(format!(
                        "{k}: not a circuit table; allowed: pump.flow, valve.area, cylinder[i].area"
                    ))
                }
            }
        }
        let mut numbers: Vec<&(String, f64)> = numbers.iter().collect();
        numbers.sort_by_key(|(k, _)| valve_first(k));
        for (k, v) in numbers {
            let v = *v;
            match k.as_str() {
                "sim.t_end" => cfg.sim.t_end = v,
                "sim.dt" => cfg.sim.dt = v,
                "sim.save_every" => {
                    if !(v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64) {
                        return Err(format!("sim.save_every = {v}: must be an integer >= 1"));
                    }
                    cfg.sim.save_every = v as usize;
                }
                _ => {
                    let key = parse_key(&cfg, k)
                        .map_err(|e| format!("{e}, sim.t_end, sim.dt, sim.save_every"))?;
                    apply(&mut cfg, key, v)?;
                }
            }
        }
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tb(t: &[f64], v: &[f64]) -> Table {
        Table::new(t.to_vec(), v.to_vec()).unwrap()
    }

    #[test]
    fn flat_keys_build_the_hydcyl4_example() {
        let want = CircuitConfig::hydcyl4();
        let mut numbers = vec![("pump.c2".to_string(), want.c2)];
        let mut tables = vec![("pump.flow".to_string(), want.flow.clone())];
        for (i, c) in want.cylinders.iter().enumerate() {
            let f = [c.k, c.ac, c.v30, c.beta, c.cd, c.rho, c.c1, c.p3_0];
            for (name, v) in CYL_FIELDS.iter().zip(f) {
                numbers.push((format!("cylinder[{}].{name}", i + 1), v));
            }
            tables.push((format!("cylinder[{}].area", i + 1), c.area.clone()));
        }
        for (k, v) in [("sim.t_end", want.sim.t_end), ("sim.dt", want.sim.dt)] {
            numbers.push((k.into(), v));
        }
        numbers.push(("sim.save_every".into(), want.sim.save_every as f64));
        numbers.push(("sim.t_skip".into(), want.sim.t_skip));
        let texts = vec![("sim.method".to_string(), "rk4".to_string())];
        assert_eq!(
            CircuitConfig::from_keys(&numbers, &texts, &tables),
            Ok(want)
        );
    }

    #[test]
    fn valve_keys_apply_before_a_cylinders_own() {
        let numbers = vec![
            ("cylinder[2].cd".to_string(), 0.5),
            ("valve.cd".to_string(), 0.7),
            ("rod.m".to_string(), 10.0),
        ];
        let tables = vec![
            ("cylinder[1].area".to_string(), tb(&[0.0], &[2.0])),
            ("valve.area".to_string(), tb(&[0.0], &[1.0])),
        ];
        let c = CircuitConfig::from_keys(&numbers, &[], &tables).unwrap();
        assert_eq!(c.cylinders.len(), 2);
        assert_eq!((c.cylinders[0].cd, c.cylinders[1].cd), (0.7, 0.5));
        assert_eq!(
            (c.cylinders[0].area.v[0], c.cylinders[1].area.v[0]),
            (2.0, 1.0)
        );
        assert_eq!(c.rod.as_ref().map(|r| r.m), Some(10.0));
    }

    #[test]
    fn bad_keys_name_themselves() {
        let e = |n: &[(&str, f64)], t: &[(&str, &str)]| {
            let n: Vec<_> = n.iter().map(|(k, v)| (k.to_string(), *v)).collect();
            let t: Vec<_> = t
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            CircuitConfig::from_keys(&n, &t, &[]).unwrap_err()
        };
        assert!(e(&[("pump.c3", 1.0)], &[]).contains("pump.c3"));
        assert!(e(&[("sim.save_every", 2.5)], &[]).contains("sim.save_every"));
        assert!(e(&[], &[("sim.method", "rk5")]).contains("rk5"));
        assert!(e(&[], &[("reference.kind", "sine")]).contains("reference.kind"));
        assert!(e(&[("cylinder[0].k", 1.0)], &[]).contains("cylinder[0]"));
    }
}
