// Solar position in the browser, so scrubbing the date or time of day never waits for the kernel.
// NOAA's solar calculator (Meeus, "Astronomical Algorithms"): accurate to about 0.01 deg for 1800-2100,
// plus the atmospheric refraction correction pvlib's SPA applies to get `apparent_elevation`
// (1010 mbar / 10 degC reference, pvlib's defaults 1013.25 mbar and 12 degC), so the numbers match
// ptl_core.labels.sun_position (pvlib) to a few hundredths of a degree. Checked against pvlib in
// tests/test_widgets_scrubber.py.

const RAD = Math.PI / 180;

export interface SunPosition {
  azimuth: number; // degrees clockwise from north, 0..360
  altitude: number; // apparent elevation in degrees (refraction included)
  elevation: number; // geometric elevation in degrees
}

/** Refraction (degrees) as pvlib's SPA computes it (pressure mbar, temperature degC). */
export function refraction(elevation: number, pressure = 1013.25, temperature = 12): number {
  if (elevation < -(0.26667 + 0.5667)) return 0; // sun below the refracted horizon: none
  return (pressure / 1010) * (283 / (273 + temperature)) * 1.02
    / (60 * Math.tan(RAD * (elevation + 10.3 / (elevation + 5.11))));
}

/** Sun position at a UTC instant (milliseconds since 1970) seen from latitude/longitude in degrees. */
export function sunPosition(utcMs: number, lat: number, lon: number): SunPosition {
  const jd = utcMs / 86400000 + 2440587.5;
  const T = (jd - 2451545.0) / 36525; // Julian centuries since J2000
  const L0 = ((280.46646 + T * (36000.76983 + T * 0.0003032)) % 360 + 360) % 360;
  const M = 357.52911 + T * (35999.05029 - 0.0001537 * T);
  const e = 0.016708634 - T * (0.000042037 + 0.0000001267 * T);
  const C = Math.sin(RAD * M) * (1.914602 - T * (0.004817 + 0.000014 * T))
    + Math.sin(RAD * 2 * M) * (0.019993 - 0.000101 * T) + Math.sin(RAD * 3 * M) * 0.000289;
  const trueLong = L0 + C;
  const omega = 125.04 - 1934.136 * T;
  const lambda = trueLong - 0.00569 - 0.00478 * Math.sin(RAD * omega);
  const eps0 = 23 + (26 + (21.448 - T * (46.815 + T * (0.00059 - T * 0.001813))) / 60) / 60;
  const eps = eps0 + 0.00256 * Math.cos(RAD * omega);
  const decl = Math.asin(Math.sin(RAD * eps) * Math.sin(RAD * lambda));
  const y = Math.tan(RAD * eps / 2) ** 2;
  const eqTime = 4 / RAD * (y * Math.sin(2 * RAD * L0) - 2 * e * Math.sin(RAD * M)
    + 4 * e * y * Math.sin(RAD * M) * Math.cos(2 * RAD * L0) - 0.5 * y * y * Math.sin(4 * RAD * L0)
    - 1.25 * e * e * Math.sin(2 * RAD * M)); // minutes
  const minutes = ((utcMs % 86400000) + 86400000) % 86400000 / 60000;
  const trueSolarTime = ((minutes + eqTime + 4 * lon) % 1440 + 1440) % 1440;
  const hourAngle = trueSolarTime / 4 < 0 ? trueSolarTime / 4 + 180 : trueSolarTime / 4 - 180;
  const phi = RAD * lat;
  const cosZen = Math.sin(phi) * Math.sin(decl) + Math.cos(phi) * Math.cos(decl) * Math.cos(RAD * hourAngle);
  const zenith = Math.acos(Math.min(1, Math.max(-1, cosZen)));
  const elevation = 90 - zenith / RAD;
  // Azimuth from north, clockwise, via atan2 (no special cases at the poles or at noon).
  const az = Math.atan2(Math.sin(RAD * hourAngle),
    Math.cos(RAD * hourAngle) * Math.sin(phi) - Math.tan(decl) * Math.cos(phi)) / RAD + 180;
  return { azimuth: ((az % 360) + 360) % 360, altitude: elevation + refraction(elevation), elevation };
}
