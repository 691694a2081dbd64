//! Typed op inputs. An op whose inputs depend on its configuration (an optional bias, a fused
//! residual or concat, a guidance input, ...) declares them as one struct of roles with
//! [`op_inputs!`] and numbers them in one function of its own, `input_slots`, which asks a
//! [`SlotOrder`] for a position per role in the order the op takes them. Everything else reads
//! the inputs by role: `infer`, `plan` and `cpu` through `take` (which checks the count), the
//! kernel bindings through the slots, and graph builders hand their values over by role through
//! `positional`. So the order lives in `input_slots` only, and a flag added or a role moved
//! cannot leave some other index behind.

/// Hands out consecutive input positions to the roles that ask, in the order they ask.
#[derive(Debug, Default)]
pub struct SlotOrder(usize);

impl SlotOrder {
    pub fn new() -> Self {
        Self::default()
    }

    /// The position of a role the op always takes.
    pub fn required(&mut self) -> usize {
        self.0 += 1;
        self.0 - 1
    }

    /// The position of a role the op takes only when `present`; none, and no position used,
    /// otherwise.
    pub fn optional(&mut self, present: bool) -> Option<usize> {
        present.then(|| self.required())
    }
}

/// Per-field expansions of [`op_inputs!`]: `T` is a role the op always takes, `Option` one it
/// may take.
#[doc(hidden)]
macro_rules! op_input_role {
    (map T, $v:expr, $f:ident) => {
        $f($v)
    };
    (map Option, $v:expr, $f:ident) => {
        $v.map(&mut $f)
    };
    (as_ref T, $v:expr) => {
        &$v
    };
    (as_ref Option, $v:expr) => {
        $v.as_ref()
    };
    (zip T, $a:expr, $b:expr) => {
        ($a, $b)
    };
    (zip Option, $a:expr, $b:expr) => {
        $a.zip($b)
    };
    (given T, $v:expr) => {
        Some($v)
    };
    (given Option, $v:expr) => {
        $v
    };
}
pub(crate) use op_input_role;

/// Defines an op's inputs by role: a struct generic over what stands for one input (a slot
/// index, a `TensorDesc`, a `HostTensor`, a graph value), each field `T` (always taken) or
/// `Option<T>` (taken depending on the op's configuration), with
/// - `ROLES`, the field names; `map`, `as_ref`, `copied` and `zip`, field by field;
/// - on the slots (`Self<usize>`, from the op's `input_slots`): `count`, `names` (the roles
///   taken, in slot order) and `take`, the inputs by role from the positional list after
///   checking its length (the error names the op, the roles and both counts);
/// - `positional`, values by role in the slots' order, for graph builders.
macro_rules! op_inputs {
    (
        $(#[$attr:meta])*
        $vis:vis struct $name:ident<T> {
            $($(#[$field_attr:meta])* $field:ident: $kind:ident $(<$inner:ident>)?),* $(,)?
        }
    ) => {
        $(#[$attr])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        $vis struct $name<T> {
            $($(#[$field_attr])* pub $field: $kind $(<$inner>)?),*
        }

        impl<T> $name<T> {
            /// Every role, in declaration order.
            pub const ROLES: &'static [&'static str] = &[$(stringify!($field)),*];

            pub fn map<U>(self, mut f: impl FnMut(T) -> U) -> $name<U> {
                $name {
                    $($field: $crate::ops::inputs::op_input_role!(map $kind, self.$field, f)),*
                }
            }

            pub fn as_ref(&self) -> $name<&T> {
                $name {
                    $($field: $crate::ops::inputs::op_input_role!(as_ref $kind, self.$field)),*
                }
            }

            /// Both sides role by role; a role one side lacks is absent.
            pub fn zip<U>(self, other: $name<U>) -> $name<(T, U)> {
                $name {
                    $($field: $crate::ops::inputs::op_input_role!(
                        zip $kind, self.$field, other.$field
                    )),*
                }
            }

            /// (role, value) per role in declaration order, `None` where absent.
            pub fn roles(self) -> Vec<(&'static str, Option<T>)> {
                vec![$((
                    stringify!($field),
                    $crate::ops::inputs::op_input_role!(given $kind, self.$field),
                )),*]
            }

            /// These values in the order of `slots`, or an error naming `op` and the first role
            /// given without a slot or with a slot but not given.
            pub fn positional(self, op: &str, slots: &$name<usize>) -> $crate::error::Result<Vec<T>> {
                let mut placed = Vec::new();
                for ((role, value), (_, slot)) in self.roles().into_iter().zip(slots.roles()) {
                    match (value, slot) {
                        (Some(v), Some(s)) => placed.push((s, v)),
                        (None, None) => {}
                        (Some(_), None) => {
                            return Err($crate::error::Error::shape(
                                op,
                                format!("`{role}` given, but the op is configured without it"),
                            ))
                        }
                        (None, Some(_)) => {
                            return Err($crate::error::Error::shape(
                                op,
                                format!("`{role}` missing, but the op is configured to take it"),
                            ))
                        }
                    }
                }
                placed.sort_by_key(|&(s, _)| s);
                Ok(placed.into_iter().map(|(_, v)| v).collect())
            }
        }

        impl<T: Copy> $name<&T> {
            pub fn copied(self) -> $name<T> {
                self.map(|v| *v)
            }
        }

        impl $name<usize> {
            /// How many inputs the op takes.
            pub fn count(&self) -> usize {
                self.roles().iter().filter(|(_, s)| s.is_some()).count()
            }

            /// The roles taken, in slot order.
            pub fn names(&self) -> Vec<&'static str> {
                let mut taken: Vec<(usize, &'static str)> = self
                    .roles()
                    .into_iter()
                    .filter_map(|(role, slot)| slot.map(|s| (s, role)))
                    .collect();
                taken.sort();
                taken.into_iter().map(|(_, role)| role).collect()
            }

            /// `inputs` by role, or an error naming `op`, the roles and both counts.
            pub fn take<'a, T>(
                &self,
                op: &str,
                inputs: &'a [T],
            ) -> $crate::error::Result<$name<&'a T>> {
                if inputs.len() != self.count() {
                    return Err($crate::error::Error::shape(
                        op,
                        format!(
                            "expects {} inputs ({}), got {}",
                            self.count(),
                            self.names().join(", "),
                            inputs.len()
                        ),
                    ));
                }
                Ok(self.map(|slot| &inputs[slot]))
            }
        }
    };
}
pub(crate) use op_inputs;

#[cfg(test)]
mod tests {
    use super::SlotOrder;

    op_inputs! {
        /// A probe: two roles always taken, two optional ones between and after them.
        pub struct Probe<T> {
            a: T,
            b: Option<T>,
            c: T,
            d: Option<T>,
        }
    }

    fn slots(b: bool, d: bool) -> Probe<usize> {
        let mut slot = SlotOrder::new();
        Probe {
            a: slot.required(),
            b: slot.optional(b),
            c: slot.required(),
            d: slot.optional(d),
        }
    }

    #[test]
    fn slots_are_consecutive_in_role_order() {
        let s = slots(false, true);
        assert_eq!(
            s,
            Probe {
                a: 0,
                b: None,
                c: 1,
                d: Some(2)
            }
        );
        assert_eq!((s.count(), s.names()), (3, vec!["a", "c", "d"]));
        assert_eq!(Probe::<usize>::ROLES, ["a", "b", "c", "d"]);
    }

    #[test]
    fn take_checks_the_count_and_reads_by_role() {
        let s = slots(true, false);
        let got = s.take("probe", &[10, 11, 12]).unwrap().copied();
        assert_eq!((got.a, got.b, got.c, got.d), (10, Some(11), 12, None));
        let e = s.take("probe", &[10, 11]).unwrap_err().to_string();
        assert!(
            e.contains("probe") && e.contains("expects 3 inputs (a, b, c), got 2"),
            "{e}"
        );
    }

    #[test]
    fn positional_follows_the_slots_and_names_a_mismatch() {
        let values = Probe {
            a: "a",
            b: None,
            c: "c",
            d: Some("d"),
        };
        assert_eq!(
            values.positional("probe", &slots(false, true)).unwrap(),
            ["a", "c", "d"]
        );
        let e = values
            .positional("probe", &slots(true, true))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`b` missing"), "{e}");
        let e = values
            .positional("probe", &slots(false, false))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`d` given"), "{e}");
    }

    #[test]
    fn zip_pairs_role_by_role() {
        let values = Probe {
            a: 'a',
            b: Some('b'),
            c: 'c',
            d: None,
        };
        let paired = slots(true, false).zip(values);
        assert_eq!(
            (paired.b, paired.c, paired.d),
            (Some((1, 'b')), (2, 'c'), None)
        );
        assert_eq!(values.as_ref().b, Some(&'b'));
    }
}
