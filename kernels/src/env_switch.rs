//! On/off switches read from the environment (`CLEANGATE_PRESTAGE`, `CLEANGATE_VISION_TUNE`,
//! `CLEANGATE_FLASH_GROUPS`, `CLEANGATE_WGMMA`, `CLEANGATE_RESID_SPLIT`, …): `1` on, `0` off, unset the switch's
//! default. Any other value is a mistake the user should hear about, so it warns once per read and keeps the
//! default rather than guessing.

/// The switch `name`: its value in the environment, or `default` when unset or not `0` / `1` (with a warning).
pub fn env_switch(name: &str, default: bool) -> bool {
    parse_switch(name, std::env::var(name).ok().as_deref(), default).unwrap_or_else(|warning| {
        eprintln!("cleangate: {warning}");
        default
    })
}

/// `value` of switch `name` → on / off; unset gives `default`; anything but `0` / `1` the warning to print.
fn parse_switch(name: &str, value: Option<&str>, default: bool) -> Result<bool, String> {
    match value {
        None => Ok(default),
        Some("1") => Ok(true),
        Some("0") => Ok(false),
        Some(v) => Err(format!("{name}={v} is not 0 or 1; using the default ({})", if default { "on" } else { "off" })),
    }
}

#[cfg(test)]
mod tests {
    use super::parse_switch;

    #[test]
    fn a_switch_is_zero_one_or_its_default() {
        for default in [false, true] {
            assert_eq!(parse_switch("S", None, default), Ok(default));
            assert_eq!(parse_switch("S", Some("1"), default), Ok(true));
            assert_eq!(parse_switch("S", Some("0"), default), Ok(false));
        }
        let e = parse_switch("CLEANGATE_X", Some("yes"), true).unwrap_err();
        assert!(e.contains("CLEANGATE_X=yes") && e.contains("(on)"), "{e}");
    }
}
