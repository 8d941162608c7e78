//! The value tables of `amb.dbc` (`VAL_`) as Rust enums: the codes every process sends and
//! compares, written once here (with a doc comment per value, which the DBC's labels lack)
//! and held to the DBC by a test: every table of the DBC is mirrored by exactly one enum, code
//! for code and label for label, and every enum mirrors a table. The generated messages
//! (`codegen.rs`) type each signal with the enum that mirrors its table.

/// Declares a value-table enum: its variants with their codes and DBC labels.
macro_rules! value_table {
    (
        $(#[$doc:meta])*
        $name:ident {
            $($(#[$vdoc:meta])* $variant:ident = $code:literal $label:literal,)+
        }
    ) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
        #[repr(u8)]
        pub enum $name {
            $($(#[$vdoc])* $variant = $code,)+
        }

        impl $name {
            /// Every value, in code order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];
            /// The enum's name (the generated messages' field type).
            pub const TYPE: &'static str = stringify!($name);

            /// The table as the DBC writes it: (code, label), in code order.
            pub fn table() -> Vec<(i64, &'static str)> {
                Self::ALL.iter().map(|v| (i64::from(v.code()), v.label())).collect()
            }

            /// The code on the wire.
            pub fn code(self) -> u8 {
                self as u8
            }

            /// The code as the decoded signal value (the codecs decode to f64).
            pub fn value(self) -> f64 {
                f64::from(self as u8)
            }

            /// The value of a code, if the table has it.
            pub fn from_code(code: u8) -> Option<$name> {
                match code {
                    $($code => Some($name::$variant),)+
                    _ => None,
                }
            }

            /// The value of a decoded signal (an exact integer of the table), if any.
            pub fn from_value(v: f64) -> Option<$name> {
                if v.fract() == 0.0 && (0.0..=255.0).contains(&v) {
                    Self::from_code(v as u8)
                } else {
                    None
                }
            }

            /// The DBC's label (`VAL_` text).
            pub fn label(self) -> &'static str {
                match self {
                    $($name::$variant => $label,)+
                }
            }
        }

        impl crate::typed::FromCode for $name {
            fn from_value(v: f64) -> Option<$name> {
                $name::from_value(v)
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(self.label())
            }
        }
    };
}

value_table! {
    /// `HOST_MODE.Command`: what the host asks of the controller (and the drive).
    HostCommand {
        /// Nothing (a HOST_MODE frame carrying only settings).
        Nop = 0 "Nop",
        /// Lift off.
        Levitate = 1 "Levitate",
        /// Land.
        Land = 2 "Land",
        /// Start tracking (with the frame's lag compensation, start angle, ramp time).
        TrackOn = 3 "TrackOn",
        /// Stop tracking (ramp out, back to hover).
        TrackOff = 4 "TrackOff",
        /// Leave a latched fault (controller) and re-arm the bridges (drive).
        ResetFault = 5 "ResetFault",
        /// Land and end the processes.
        Shutdown = 6 "Shutdown",
    }
}

value_table! {
    /// `HOST_FAULT.FaultAction`.
    FaultAction {
        /// Inject the frame's fault now, until cleared.
        Inject = 0 "Inject",
        /// Clear injected faults of the frame's class and target.
        Clear = 1 "Clear",
        /// Clear every injected fault and end every scheduled one.
        ClearAll = 2 "ClearAll",
    }
}

value_table! {
    /// The drive's fault code (`DRV_STATUS.DriveFault`, `FD_SENS.DriveFault`).
    DriveFault {
        /// No fault.
        None = 0 "None",
        /// Watchdog: no valid duty set for the watchdog's periods, bridges latched off.
        Watchdog = 1 "Watchdog",
        /// Overcurrent.
        Overcurrent = 2 "Overcurrent",
        /// DC link below 70 % of its nominal voltage.
        DcLinkUndervoltage = 3 "DcLinkUndervoltage",
        /// A coil open circuit.
        CoilOpen = 4 "CoilOpen",
        /// A bridge stopped switching.
        BridgeFailure = 5 "BridgeFailure",
    }
}

value_table! {
    /// The controller's supervisor state (`TEL_CTL.CtlState`, `HB_CTL.State`).
    CtlState {
        /// Starting.
        Init = 0 "Init",
        /// On the backup bearings, no force.
        Idle = 1 "Idle",
        /// Smooth ramp from the backup bearing to the centre.
        LiftOff = 2 "LiftOff",
        /// Levitating at the centre.
        Hover = 3 "Hover",
        /// Following the cutting trajectory.
        Tracking = 4 "Tracking",
        /// Smooth ramp down onto the backup bearing.
        Landing = 5 "Landing",
        /// Latched fault (bridges off, or landed after a fault).
        Fault = 6 "Fault",
    }
}

value_table! {
    /// Why the supervisor changed state (`HB_CTL.Cause`).
    CtlCause {
        /// No cause.
        None = 0 "None",
        /// A host command.
        HostCommand = 1 "HostCommand",
        /// Lift-off finished.
        LiftOffDone = 2 "LiftOffDone",
        /// Landing finished.
        LandingDone = 3 "LandingDone",
        /// Sensor frames stopped.
        SensorTimeout = 4 "SensorTimeout",
        /// Too many sensor sets failed the E2E check.
        E2eError = 5 "E2EError",
        /// Implausible sensor values.
        Implausible = 6 "Implausible",
        /// A limit was exceeded.
        LimitExceeded = 7 "LimitExceeded",
        /// The drive reported a fault or switched the bridges off.
        DriveFault = 8 "DriveFault",
        /// Process start.
        Startup = 9 "Startup",
    }
}

value_table! {
    /// The host's heartbeat state (`HB_HOST.State`).
    HostState {
        /// Starting.
        Init = 0 "Init",
        /// Running (and pacing a lockstep plant through `Uptime`).
        Running = 1 "Running",
        /// Stopping: the plant runs to its end unpaced.
        Stopping = 2 "Stopping",
    }
}

value_table! {
    /// The plant's heartbeat state (`HB_PLANT.State`).
    PlantState {
        /// Starting.
        Init = 0 "Init",
        /// Waiting for the controller's first duty set.
        WaitingForController = 1 "WaitingForController",
        /// Running.
        Running = 2 "Running",
        /// Bridges latched off (watchdog).
        BridgesOff = 3 "BridgesOff",
        /// Stopping (duration reached, shutdown or signal).
        Stopping = 4 "Stopping",
    }
}

/// Every value-table enum: its name and its table as the DBC writes it.
pub fn all_tables() -> [(&'static str, Vec<(i64, &'static str)>); 7] {
    [
        (HostCommand::TYPE, HostCommand::table()),
        (FaultAction::TYPE, FaultAction::table()),
        (DriveFault::TYPE, DriveFault::table()),
        (CtlState::TYPE, CtlState::table()),
        (CtlCause::TYPE, CtlCause::table()),
        (HostState::TYPE, HostState::table()),
        (PlantState::TYPE, PlantState::table()),
    ]
}

/// The enum that mirrors a DBC value table exactly, if one does.
pub fn enum_for(table: &[(i64, String)]) -> Option<&'static str> {
    all_tables().into_iter().find_map(|(name, t)| {
        (t.len() == table.len() && t.iter().zip(table).all(|(a, b)| a.0 == b.0 && a.1 == b.1))
            .then_some(name)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Catalog;

    #[test]
    fn every_table_of_amb_dbc_has_its_enum_and_every_enum_a_table() {
        use crate::messages::HostFault;
        use crate::Message;
        let mut used = std::collections::BTreeSet::new();
        for m in Catalog::amb().messages() {
            for s in m.signals.iter().filter(|s| !s.values.is_empty()) {
                // The fault classes live with their behaviour, in the plant
                // (`plant_emulator::faults::FaultClass`, held to this table by its own test).
                if m.name == HostFault::NAME && s.name == HostFault::FAULT_CLASS.name {
                    continue;
                }
                let e = enum_for(&s.values)
                    .unwrap_or_else(|| panic!("{}.{}: no enum mirrors its table", m.name, s.name));
                used.insert(e);
            }
        }
        for (name, t) in all_tables() {
            assert!(used.contains(name), "{name} mirrors no table of amb.dbc");
            // Matched by content: no two enums may have the same table.
            let same = all_tables().iter().filter(|(_, u)| *u == t).count();
            assert_eq!(same, 1, "{name}'s table is another enum's too");
        }
    }

    macro_rules! check {
        ($($t:ident),+) => {
            $(
                for v in $t::ALL {
                    assert_eq!($t::from_code(v.code()), Some(*v));
                    assert_eq!($t::from_value(v.value()), Some(*v));
                }
                assert_eq!($t::from_value(0.5), None);
                assert_eq!($t::from_code(200), None);
            )+
        };
    }

    #[test]
    fn codes_round_trip() {
        check!(
            HostCommand,
            FaultAction,
            DriveFault,
            CtlState,
            CtlCause,
            HostState,
            PlantState
        );
    }

    #[test]
    fn a_table_that_differs_in_one_label_has_no_enum() {
        let mut t: Vec<(i64, String)> = CtlState::table()
            .into_iter()
            .map(|(c, l)| (c, l.to_string()))
            .collect();
        assert_eq!(enum_for(&t), Some("CtlState"));
        t[3].1 = "Hovering".into();
        assert_eq!(enum_for(&t), None);
        t.pop();
        assert_eq!(enum_for(&t[..3]), None);
    }
}
