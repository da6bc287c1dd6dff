//! How a run ended: one enumeration for both models, each variant with its numeric code (as
//! stored in the `status` metric and in result files) and its text (see docs/status.md).
//!
//! Codes 0, 1, 3 and 4 mean the same for both models; code 2 is model-specific: the servo's
//! load pressure left the physical range |x3| ≤ Ps (the run goes on and is flagged), the
//! circuit's chamber volume reached zero (the run stops).

/// The model a status belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    Servo,
    Circuit,
}

impl ModelKind {
    pub const fn name(self) -> &'static str {
        match self {
            ModelKind::Servo => "servo",
            ModelKind::Circuit => "circuit",
        }
    }
}

/// The outcome of one run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// ran to t_end
    Ok,
    /// a state or a watched value turned non-finite (stopped at `t_stop`)
    NonFinite,
    /// servo: |x3| > Ps at some grid point (the run goes on)
    PressureRange,
    /// circuit: a chamber volume V3 ≤ 0, the piston bottomed out (rod model; stopped)
    ChamberVolume,
    /// the configuration was refused before running
    Invalid,
    /// cancelled before it finished
    Cancelled,
    /// a law outside the core (a Python controller) raised an error (stopped at `t_stop`)
    LawError,
}

impl Status {
    /// Every status with the models it applies to, in code order.
    pub const ALL: [(Status, &'static [ModelKind]); 7] = [
        (Status::Ok, &[ModelKind::Servo, ModelKind::Circuit]),
        (Status::NonFinite, &[ModelKind::Servo, ModelKind::Circuit]),
        (Status::PressureRange, &[ModelKind::Servo]),
        (Status::ChamberVolume, &[ModelKind::Circuit]),
        (Status::Invalid, &[ModelKind::Servo, ModelKind::Circuit]),
        (Status::Cancelled, &[ModelKind::Servo, ModelKind::Circuit]),
        (Status::LawError, &[ModelKind::Servo]),
    ];

    /// The numeric code stored in the `status` metric.
    pub const fn code(self) -> u8 {
        match self {
            Status::Ok => 0,
            Status::NonFinite => 1,
            Status::PressureRange | Status::ChamberVolume => 2,
            Status::Invalid => 3,
            Status::Cancelled => 4,
            Status::LawError => 5,
        }
    }

    /// A short identifier.
    pub const fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NonFinite => "non_finite",
            Status::PressureRange => "pressure_range",
            Status::ChamberVolume => "chamber_volume",
            Status::Invalid => "invalid",
            Status::Cancelled => "cancelled",
            Status::LawError => "law_error",
        }
    }

    /// The text shown to a user.
    pub const fn text(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NonFinite => "non-finite state",
            Status::PressureRange => "pressure left the physical range",
            Status::ChamberVolume => "chamber volume reached zero",
            Status::Invalid => "invalid parameters",
            Status::Cancelled => "cancelled",
            Status::LawError => "the controller raised an error",
        }
    }

    /// The status with `code` for `model`, if any.
    pub fn from_code(model: ModelKind, code: u8) -> Option<Status> {
        Status::ALL
            .iter()
            .find(|(s, m)| s.code() == code && m.contains(&model))
            .map(|(s, _)| *s)
    }

    /// True when a run with this status counts as failed in the metrics (no numbers to trust).
    pub const fn failed(self) -> bool {
        matches!(
            self,
            Status::NonFinite
                | Status::Invalid
                | Status::Cancelled
                | Status::ChamberVolume
                | Status::LawError
        )
    }
}

/// The table exported to Python: (model, code, name, text) for every status of every model.
pub fn table() -> Vec<(&'static str, u8, &'static str, &'static str)> {
    let mut out = Vec::new();
    for model in [ModelKind::Servo, ModelKind::Circuit] {
        for (s, ms) in Status::ALL {
            if ms.contains(&model) {
                out.push((model.name(), s.code(), s.name(), s.text()));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_code_has_one_meaning_per_model() {
        for model in [ModelKind::Servo, ModelKind::Circuit] {
            for code in 0..=4u8 {
                let n = Status::ALL
                    .iter()
                    .filter(|(s, m)| s.code() == code && m.contains(&model))
                    .count();
                assert_eq!(n, 1, "{} code {code}", model.name());
            }
            assert_eq!(Status::from_code(model, 6), None);
        }
        assert_eq!(
            Status::from_code(ModelKind::Servo, 2),
            Some(Status::PressureRange)
        );
        assert_eq!(
            Status::from_code(ModelKind::Circuit, 2),
            Some(Status::ChamberVolume)
        );
        assert_eq!(table().len(), 11);
    }
}
