"""Label-quality audits: find bad LED labels, clock offsets, mocap and data faults in a recording.

Each audit is a pure function over the frame index (and, for the model audits, a predictions
table); `run_audit` runs them all on a recording and stores the findings in the project's SQLite
store, where the dashboard's review page reads them. See docs/audits.md.
"""

from ledpretext.audit.exclusions import format_exclusion_list, write_exclusion_list
from ledpretext.audit.findings import KINDS, Finding, Kind
from ledpretext.audit.run import AuditConfig, AuditResult, audit_index, run_audit
from ledpretext.audit.store import AuditStore, ExclusionRule

__all__ = [
    "KINDS",
    "AuditConfig",
    "AuditResult",
    "AuditStore",
    "ExclusionRule",
    "Finding",
    "Kind",
    "audit_index",
    "format_exclusion_list",
    "run_audit",
    "write_exclusion_list",
]
