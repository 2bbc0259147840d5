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
_NON_COMMERCIAL_NAMES = {"LicenseRef-Something-Something-v2"}
_NC = re.compile(r"(^|-)NC(-|$)", re.IGNORECASE)


def is_non_commercial(license: str | None) -> bool:
    """True for Creative Commons NC variants (any version) and the named research-only terms above."""
    if not license:
        return False
    return license in _NON_COMMERCIAL_NAMES or bool(_NC.search(license))


def hub_id(license: str) -> str:
    """The Hugging Face Hub's spelling of a licence in card metadata: SPDX ids in lower case,
    anything else (a dataset's own terms) as `other`."""
    if license.startswith("LicenseRef-") or license == UNSTATED:
        return "other"
    return license.lower()
