"""The SINR link model of a profile's optional ``[radio]`` table: SINR -> CQI -> spectral efficiency -> rate.

Constants and their sources:

* ``CQI_EFFICIENCY``: 3GPP TS 38.214 V16, Table 5.2.2.1-2 ("4-bit CQI Table 1", QPSK/16QAM/64QAM),
  column "efficiency" (information bits per resource element), CQI 1..15; CQI 0 = out of range.
* ``CQI_SINR_THRESHOLDS_DB``: the SINR (dB) from which each CQI 1..15 is reported, i.e. the 10 % BLER
  switching points of the CQI table 1 MCSs on an AWGN channel. 38.214 does not give them (the mapping is
  left to the UE); these are the commonly used link-level values (rounded) of e.g. the Vienna LTE/5G
  link-level simulators and Kawser et al., "Downlink SNR to CQI Mapping for Different Multiple Antenna
  Techniques in LTE", IJIEE 2(5), 2012: roughly 2 dB per CQI step from -6.7 dB. Override them in the
  ``[radio]`` table (``cqi_sinr_thresholds_db``) if you have a measured mapping.
* ``outage_sinr_db`` (default -6.7 dB, the CQI 1 threshold): below it the UE cannot decode even CQI 1, so
  the link loses 100 % of packets.
* rate = efficiency * ``bandwidth_mhz`` * 1e6 * ``share`` * (1 - ``overhead``): ``share`` is the fraction of
  the cell's resources this UE gets (scheduler), ``overhead`` the reference signals/control share (about
  0.14 for NR FR1 per 38.306's throughput formula, which uses OH = 0.14 in FR1 downlink, 0.08 uplink).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

from netem_profiles import bounds
from netem_profiles.constants import DIRECTIONS
from netem_profiles.errors import ProfileError
from netem_profiles.spec import NetemSpec

CQI_EFFICIENCY = (
    0.1523,
    0.2344,
    0.3770,
    0.6016,
    0.8770,
    1.1758,
    1.4766,
    1.9141,
    2.4063,
    2.7305,
    3.3223,
    3.9023,
    4.5234,
    5.1152,
    5.5547,
)
CQI_SINR_THRESHOLDS_DB = (-6.7, -4.7, -2.3, 0.2, 2.4, 4.3, 5.9, 8.1, 10.3, 11.7, 14.1, 16.3, 18.7, 21.0, 22.7)

RADIO_FIELDS = {"bandwidth_mhz", "share", "overhead", "outage_sinr_db", "links", "cqi_sinr_thresholds_db"}


@dataclass(frozen=True)
class Radio:
    bandwidth_mhz: float = 20.0
    share: float = 1.0
    overhead: float = 0.14
    outage_sinr_db: float = CQI_SINR_THRESHOLDS_DB[0]
    links: tuple[str, ...] = DIRECTIONS
    cqi_sinr_thresholds_db: tuple[float, ...] = CQI_SINR_THRESHOLDS_DB

    def cqi(self, sinr_db: float) -> int:
        """CQI 0..15 reported at this SINR."""
        return bisect.bisect_right(self.cqi_sinr_thresholds_db, sinr_db)

    def rate_bps(self, sinr_db: float) -> float:
        c = self.cqi(sinr_db)
        if c == 0:
            return 0.0
        return CQI_EFFICIENCY[c - 1] * self.bandwidth_mhz * 1e6 * self.share * (1.0 - self.overhead)

    def apply(self, spec: NetemSpec, sinr_db: float | None) -> NetemSpec:
        """The link under this SINR: rate capped by the radio rate, 100 % loss in outage."""
        if sinr_db is None:
            return spec
        if sinr_db < self.outage_sinr_db or self.cqi(sinr_db) == 0:
            return spec.with_(loss_model="random", loss=1.0, loss_corr=0.0, loss_params=())
        rate = round(self.rate_bps(sinr_db), -3)  # whole kbit/s: renders cleanly for tc
        if spec.rate_bps and spec.rate_bps <= rate:
            return spec
        return spec.with_(rate_bps=rate)


def _finite(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def parse_radio(table: dict[str, Any], where: str) -> Radio:
    """The ``[radio]`` table, validated (:class:`ProfileError` names the file and the field)."""
    unknown = set(table) - RADIO_FIELDS
    if unknown:
        raise ProfileError(
            f"{where}: [radio]: unknown field {sorted(unknown)[0]!r} (known: {', '.join(sorted(RADIO_FIELDS))})"
        )
    kw: dict[str, Any] = {}
    for key in ("bandwidth_mhz", "share", "overhead", "outage_sinr_db"):
        if key in table:
            v = table[key]
            if not _finite(v):
                raise ProfileError(f"{where}: [radio]: field {key!r}: expected a finite number, got {v!r}")
            kw[key] = float(v)
    if not bounds.BANDWIDTH_MHZ.contains(kw.get("bandwidth_mhz", 20.0)):
        raise ProfileError(f"{where}: [radio]: field 'bandwidth_mhz': must be {bounds.BANDWIDTH_MHZ.describe()}")
    if not bounds.SINR_DB.contains(kw.get("outage_sinr_db", 0.0)):
        raise ProfileError(f"{where}: [radio]: field 'outage_sinr_db': must be {bounds.SINR_DB.describe()}")
    if not 0 < kw.get("share", 1.0) <= 1:
        raise ProfileError(f"{where}: [radio]: field 'share': must be in (0, 1]")
    if not 0 <= kw.get("overhead", 0.0) < 1:
        raise ProfileError(f"{where}: [radio]: field 'overhead': must be in [0, 1)")
    if "links" in table:
        links = table["links"]
        if not isinstance(links, list) or not links or any(x not in DIRECTIONS for x in links):
            raise ProfileError(f"{where}: [radio]: field 'links': expected a list of 'uplink'/'downlink'")
        kw["links"] = tuple(links)
    if "cqi_sinr_thresholds_db" in table:
        th = table["cqi_sinr_thresholds_db"]
        if (
            not isinstance(th, list)
            or len(th) != 15
            or not all(_finite(x) and bounds.SINR_DB.contains(x) for x in th)
            or list(th) != sorted(th)
        ):
            raise ProfileError(
                f"{where}: [radio]: field 'cqi_sinr_thresholds_db': expected 15 increasing numbers "
                f"{bounds.SINR_DB.describe()}"
            )
        kw["cqi_sinr_thresholds_db"] = tuple(float(x) for x in th)
        kw.setdefault("outage_sinr_db", float(th[0]))
    return Radio(**kw)
