"""The terms each training row was published under, and which of them forbid commercial use.

A manifest row records its `license`: an SPDX id where one exists (`CC-BY-NC-4.0`), or a
`LicenseRef-...` name for a dataset's own terms (SPDX's convention for licences it does not list).
The default per source kind is what each dataset's publisher states, declared on its `Source`
class (sources/: `license=`); docs/remote-data.md says where each was checked. A recipe's `license:`
on a source replaces the default.
"""

from __future__ import annotations

import re

UNSTATED = "unstated"  # rows whose source states no licence (MCAP logs, probe demos, old manifests)

# Terms that are not an SPDX "NC" licence but still restrict use to research: SS-v2's own licence
# grants non-commercial research use only.
_NON_COMMERCIAL_NAMES = {"licenseref-something-something-v2"}
# after _words(): CC's NC element however it is spelled (CC-BY-NC-4.0, "CC BY-NC 4.0",
# cc_by_nc_sa_4.0, "Attribution-NonCommercial 4.0 International", "non-commercial research use")
_NC = re.compile(r"(^|-)(NC|NONCOMMERCIAL|NON-COMMERCIAL|RESEARCH-ONLY|RESEARCH-USE-ONLY)(-|$)")

# SPDX ids recipes use for data (https://spdx.org/licenses/): every Creative Commons licence of
# versions 1.0-4.0, and the data and software licences datasets are published under
_CC = [f"CC-{k}-{v}" for k in ("BY", "BY-SA", "BY-ND", "BY-NC", "BY-NC-SA", "BY-NC-ND")
       for v in ("1.0", "2.0", "2.5", "3.0", "4.0")]
SPDX_IDS = {x.lower(): x for x in [
    *_CC, "CC0-1.0", "CC-PDDC", "CC-BY-3.0-IGO", "CC-BY-SA-3.0-IGO", "CC-BY-NC-SA-3.0-IGO", "CC-BY-NC-ND-3.0-IGO",
    "ODbL-1.0", "ODC-By-1.0", "PDDL-1.0", "CDLA-Permissive-1.0", "CDLA-Permissive-2.0", "CDLA-Sharing-1.0",
    "O-UDA-1.0", "C-UDA-1.0", "MIT", "MIT-0", "Apache-2.0", "BSD-2-Clause", "BSD-3-Clause", "BSD-3-Clause-Clear",
    "ISC", "Zlib", "Unlicense", "MPL-2.0", "AFL-3.0", "Artistic-2.0", "BSL-1.0", "EPL-2.0", "WTFPL",
    "GPL-2.0-only", "GPL-2.0-or-later", "GPL-3.0-only", "GPL-3.0-or-later", "LGPL-2.1-only", "LGPL-2.1-or-later",
    "LGPL-3.0-only", "LGPL-3.0-or-later", "AGPL-3.0-only", "AGPL-3.0-or-later", "CreativeML-OpenRAIL-M",
    "OpenRAIL", "OpenRAIL-M", "Llama2", "Llama3"]}
_LICENSE_REF = re.compile(r"LicenseRef-[A-Za-z0-9.-]+")


def _words(text: str) -> str:
    """Upper case, with spaces, underscores and slashes as dashes: one spelling to match."""
    return re.sub(r"[\s_/]+", "-", text.strip()).upper()


def is_non_commercial(license: str | None) -> bool:
    """True for Creative Commons NC variants (any version, in any of the spellings above) and the
    named research-only terms."""
    if not license:
        return False
    return license.strip().lower() in _NON_COMMERCIAL_NAMES or bool(_NC.search(_words(license)))


def license_problem(value: str) -> str | None:
    """Why `value` is not a licence a recipe may state (None when it is): an SPDX id from
    SPDX_IDS (any case) or `LicenseRef-` and letters, digits, '.' or '-'. The message suggests
    the SPDX id a free-text spelling means, when there is one."""
    if value.lower() in SPDX_IDS or _LICENSE_REF.fullmatch(value):
        return None
    guess = SPDX_IDS.get(_words(value).lower())
    hint = (f"did you mean {guess!r}?" if guess else
            "use an SPDX id (CC-BY-NC-4.0, CC-BY-4.0, Apache-2.0...) or LicenseRef-<name> for a dataset's own terms")
    return f"{value!r} is not an SPDX licence id: {hint}"


def spdx_id(value: str) -> str:
    """The canonical spelling of an accepted recipe licence (SPDX ids are case-insensitive)."""
    return SPDX_IDS.get(value.lower(), value)


def hub_id(license: str) -> str:
    """The Hugging Face Hub's spelling of a licence in card metadata: SPDX ids in lower case,
    anything else (a dataset's own terms) as `other`."""
    if license.startswith("LicenseRef-") or license == UNSTATED:
        return "other"
    return license.lower()
