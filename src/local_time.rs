//! The ward's clock: every time a person reads (a card's summary and detail, the pages, the
//! picture) is written in the ward's time zone, with its abbreviation where the time stands
//! alone ("next BG 03:52 CST"). Machine fields (JSON) stay RFC 3339.
//!
//! Why a zone and not an offset: a card that reads "08:52" to a ward five hours behind UTC
//! sends a nurse five hours late, and an offset taken from one time is wrong across a
//! daylight-saving change (a forecast drawn over the night of the change shows each time in the
//! offset in force at it). The zone database is compiled in (`jiff`'s bundled tzdb), so an image
//! without `/usr/share/zoneinfo` still knows `America/Chicago`.

use jiff::tz::TimeZone;
use time::OffsetDateTime;

/// The ward's time zone, by its IANA name.
#[derive(Debug, Clone)]
pub struct WardZone {
    name: String,
    zone: TimeZone,
}

impl PartialEq for WardZone {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

/// Why a time zone was refused.
#[derive(Debug, thiserror::Error)]
#[error(
    "--time-zone {name:?} is not a time zone this build knows: give an IANA name such as America/Chicago, Europe/Berlin or UTC"
)]
pub struct UnknownZone {
    /// The name given.
    pub name: String,
}

impl Default for WardZone {
    /// UTC: the engine's and the tests' zone when none is configured.
    fn default() -> Self {
        WardZone { name: "UTC".into(), zone: TimeZone::UTC }
    }
}

impl WardZone {
    /// The zone of an IANA name (`America/Chicago`, `UTC`).
    pub fn named(name: &str) -> Result<Self, UnknownZone> {
        let zone = TimeZone::get(name).map_err(|_| UnknownZone { name: name.into() })?;
        Ok(WardZone { name: name.into(), zone })
    }

    /// The machine's zone (`TZ`, else `/etc/localtime`), UTC when it cannot be told.
    pub fn system() -> Self {
        let zone = TimeZone::try_system().unwrap_or(TimeZone::UTC);
        let name = zone.iana_name().unwrap_or("UTC").to_string();
        WardZone { name, zone }
    }

    /// The IANA name.
    pub fn name(&self) -> &str {
        &self.name
    }

    fn zoned(&self, t: OffsetDateTime) -> jiff::ZonedDateTime {
        let ts = jiff::Timestamp::from_nanosecond(t.unix_timestamp_nanos()).unwrap_or(jiff::Timestamp::UNIX_EPOCH);
        ts.to_zoned_datetime(self.zone.clone())
    }

    /// The ward's midnight that starts `date` (`2026-03-08`), the start of a day on a page's
    /// filter; `None` for a text that is not a date.
    pub fn start_of_day(&self, date: &str) -> Option<OffsetDateTime> {
        let d: jiff::civil::Date = date.trim().parse().ok()?;
        let z = d.to_zoned_datetime(self.zone.clone()).ok()?;
        OffsetDateTime::from_unix_timestamp_nanos(z.timestamp().as_nanosecond()).ok()
    }

    /// The ward's clock at `t`: hour, minute and second.
    pub fn hms(&self, t: OffsetDateTime) -> (i8, i8, i8) {
        let z = self.zoned(t);
        (z.hour(), z.minute(), z.second())
    }

    /// `03:52`, the clock time on the ward.
    pub fn hm(&self, t: OffsetDateTime) -> String {
        self.zoned(t).strftime("%H:%M").to_string()
    }

    /// The zone's abbreviation at `t` (`CST`, `CDT`, `IST`), or its offset (`+0530`) where the
    /// database has no abbreviation.
    pub fn abbreviation(&self, t: OffsetDateTime) -> String {
        self.zoned(t).strftime("%Z").to_string()
    }

    /// `03:52 CST`: a time that stands alone.
    pub fn clock(&self, t: OffsetDateTime) -> String {
        format!("{} {}", self.hm(t), self.abbreviation(t))
    }

    /// `2026-03-02 03:52`.
    pub fn date_hm(&self, t: OffsetDateTime) -> String {
        self.zoned(t).strftime("%Y-%m-%d %H:%M").to_string()
    }

    /// `2026-03-02 03:52 CST`.
    pub fn date_clock(&self, t: OffsetDateTime) -> String {
        format!("{} {}", self.date_hm(t), self.abbreviation(t))
    }

    /// `America/Chicago, CDT = UTC-05:00` at `t` (`UTC` for UTC): the zone named once on a
    /// page, a card or a picture.
    pub fn describe(&self, t: OffsetDateTime) -> String {
        let seconds = self.zoned(t).offset().seconds();
        let abbreviation = self.abbreviation(t);
        if seconds == 0 && abbreviation == self.name {
            return self.name.clone();
        }
        let sign = if seconds < 0 { '-' } else { '+' };
        let (h, m) = (seconds.abs() / 3600, seconds.abs() % 3600 / 60);
        format!("{}, {abbreviation} = UTC{sign}{h:02}:{m:02}", self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use time::macros::datetime;

    #[test]
    fn a_utc_time_is_read_on_the_wards_clock() {
        let t = datetime!(2026-03-02 08:52 UTC);
        assert_eq!(WardZone::named("America/Chicago").unwrap().clock(t), "02:52 CST");
        assert_eq!(WardZone::named("America/New_York").unwrap().clock(t), "03:52 EST");
        assert_eq!(WardZone::named("Europe/Berlin").unwrap().clock(t), "09:52 CET");
        assert_eq!(WardZone::named("Asia/Kolkata").unwrap().clock(t), "14:22 IST");
        assert_eq!(WardZone::default().clock(t), "08:52 UTC");
    }

    #[test]
    fn the_same_zone_changes_its_offset_at_daylight_saving() {
        // US clocks spring forward at 02:00 local on 2026-03-08 (08:00 UTC).
        let chicago = WardZone::named("America/Chicago").unwrap();
        assert_eq!(chicago.clock(datetime!(2026-03-08 07:30 UTC)), "01:30 CST");
        assert_eq!(chicago.clock(datetime!(2026-03-08 08:30 UTC)), "03:30 CDT");
        assert_eq!(chicago.describe(datetime!(2026-03-08 08:30 UTC)), "America/Chicago, CDT = UTC-05:00");
        assert_eq!(WardZone::default().describe(datetime!(2026-03-08 08:30 UTC)), "UTC");
    }

    #[test]
    fn a_day_starts_at_the_wards_midnight() {
        let chicago = WardZone::named("America/Chicago").unwrap();
        assert_eq!(chicago.start_of_day("2026-03-02"), Some(datetime!(2026-03-02 06:00 UTC)));
        assert_eq!(chicago.start_of_day("2026-07-02"), Some(datetime!(2026-07-02 05:00 UTC)));
        assert_eq!(chicago.start_of_day("2026-13-02"), None);
        assert_eq!(chicago.start_of_day("yesterday"), None);
    }

    #[test]
    fn an_unknown_zone_is_refused_by_name() {
        let e = WardZone::named("Mars/Olympus").unwrap_err();
        assert!(e.to_string().contains("\"Mars/Olympus\""), "{e}");
    }
}
