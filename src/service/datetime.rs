//! RFC 3339 date-times for the job list's `datetime` filter: parsed (any offset) to UTC
//! milliseconds and written back in the store's timestamp form, `YYYY-MM-DDTHH:MM:SS.sssZ`
//! (what `created`, `started` and `finished` carry), which sorts as text in time order. The
//! calendar arithmetic is the proleptic Gregorian days-from-civil conversion; no calendar crate.

/// An instant in UTC milliseconds since 1970, and whether the text named it exactly (no
/// digits below the millisecond).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Instant {
    pub ms: i64,
    pub exact: bool,
}

fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = if z >= 0 { z } else { z - 146_096 } / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

fn days_in_month(y: i64, m: i64) -> i64 {
    match m {
        2 if (y % 4 == 0 && y % 100 != 0) || y % 400 == 0 => 29,
        2 => 28,
        4 | 6 | 9 | 11 => 30,
        _ => 31,
    }
}

/// The first and last instants the store's form can hold (years 0001-9999).
const MIN_MS: i64 = -62_135_596_800_000;
const MAX_MS: i64 = 253_402_300_799_999;

/// Parses an RFC 3339 date-time (`2026-12-18T10:00:00Z`, `2026-12-18t12:00:00.25+02:00`).
pub fn parse(s: &str) -> Result<Instant, String> {
    let b = s.as_bytes();
    let bad = || format!("'{s}' is not an RFC 3339 date-time (e.g. 2026-12-18T10:00:00Z)");
    let num = |from: usize, len: usize| -> Result<i64, String> {
        let part = b.get(from..from + len).ok_or_else(bad)?;
        if !part.iter().all(u8::is_ascii_digit) {
            return Err(bad());
        }
        Ok(part.iter().fold(0, |n, d| n * 10 + i64::from(d - b'0')))
    };
    let at = |i: usize, allowed: &[u8]| b.get(i).is_some_and(|c| allowed.contains(c));
    if !(at(4, b"-") && at(7, b"-") && at(10, b"Tt ") && at(13, b":") && at(16, b":")) {
        return Err(bad());
    }
    let (y, mo, d) = (num(0, 4)?, num(5, 2)?, num(8, 2)?);
    let (h, mi, sec) = (num(11, 2)?, num(14, 2)?, num(17, 2)?);
    if !(1..=12).contains(&mo) || d < 1 || d > days_in_month(y, mo) || h > 23 || mi > 59 {
        return Err(bad());
    }
    // A leap second is the last millisecond of its minute.
    let (sec, leap) = match sec {
        0..=59 => (sec, false),
        60 => (59, true),
        _ => return Err(bad()),
    };
    let mut i = 19;
    let (mut frac_ms, mut exact) = (0, true);
    if at(i, b".") {
        i += 1;
        let start = i;
        while b.get(i).is_some_and(u8::is_ascii_digit) {
            i += 1;
        }
        let digits = &b[start..i];
        if digits.is_empty() || digits.len() > 9 {
            return Err(bad());
        }
        for k in 0..3 {
            frac_ms = frac_ms * 10 + digits.get(k).map_or(0, |d| i64::from(d - b'0'));
        }
        exact = digits.iter().skip(3).all(|d| *d == b'0');
    }
    let offset_min = match b.get(i) {
        Some(b'Z' | b'z') if i + 1 == b.len() => 0,
        Some(sign @ (b'+' | b'-')) if i + 6 == b.len() && at(i + 3, b":") => {
            let (oh, om) = (num(i + 1, 2)?, num(i + 4, 2)?);
            if oh > 23 || om > 59 {
                return Err(bad());
            }
            if *sign == b'+' {
                oh * 60 + om
            } else {
                -(oh * 60 + om)
            }
        }
        _ => return Err(bad()),
    };
    let secs = days_from_civil(y, mo, d) * 86_400 + h * 3600 + mi * 60 + sec - offset_min * 60;
    let ms = if leap {
        secs * 1000 + 999
    } else {
        secs * 1000 + frac_ms
    };
    if !(MIN_MS..=MAX_MS).contains(&ms) {
        return Err(format!("'{s}' is outside the years 0001-9999 in UTC"));
    }
    Ok(Instant {
        ms,
        exact: exact && !leap,
    })
}

/// `ms` in the store's form, `YYYY-MM-DDTHH:MM:SS.sssZ` (UTC).
pub fn format_ms(ms: i64) -> String {
    let ms = ms.clamp(MIN_MS, MAX_MS);
    let (days, rem) = (ms.div_euclid(86_400_000), ms.rem_euclid(86_400_000));
    let (y, m, d) = civil_from_days(days);
    let (h, rem) = (rem / 3_600_000, rem % 3_600_000);
    let (mi, rem) = (rem / 60_000, rem % 60_000);
    format!(
        "{y:04}-{m:02}-{d:02}T{h:02}:{mi:02}:{:02}.{:03}Z",
        rem / 1000,
        rem % 1000
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_date_times_become_the_stores_utc_form() {
        let utc = |s: &str| format_ms(parse(s).unwrap().ms);
        assert_eq!(utc("1970-01-01T00:00:00Z"), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc("2026-12-18T10:00:00Z"), "2026-12-18T10:00:00.000Z");
        assert_eq!(
            utc("2026-12-18t12:30:00.25+02:00"),
            "2026-12-18T10:30:00.250Z"
        );
        assert_eq!(utc("2026-12-31T23:30:00-01:00"), "2027-01-01T00:30:00.000Z");
        assert_eq!(
            utc("2024-02-29 08:00:00.123456z"),
            "2024-02-29T08:00:00.123Z"
        );
        assert_eq!(utc("2016-12-31T23:59:60Z"), "2016-12-31T23:59:59.999Z");
        assert_eq!(utc("1969-12-31T23:59:59.999Z"), "1969-12-31T23:59:59.999Z");
        assert_eq!(
            parse("1970-01-01T00:00:00.0001Z").unwrap(),
            Instant {
                ms: 0,
                exact: false
            }
        );
        assert_eq!(
            parse("1970-01-01T00:00:01.000000Z").unwrap(),
            Instant {
                ms: 1000,
                exact: true
            }
        );
        assert_eq!(parse("2000-03-01T00:00:00Z").unwrap().ms, 951_868_800_000);
        for bad in [
            "2026-12-18",
            "2026-12-18T10:00:00",
            "2026-13-01T00:00:00Z",
            "2023-02-29T00:00:00Z",
            "2026-12-18T24:00:00Z",
            "2026-12-18T10:00:00+2:00",
            "2026-12-18T10:00:00.Z",
            "2026-12-18T10:00:00Zjunk",
            "0000-01-01T00:00:00Z",
            "now",
        ] {
            assert!(parse(bad).is_err(), "{bad} accepted");
        }
    }
}
