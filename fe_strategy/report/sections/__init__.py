"""The sections of the paper report: one builder per section of the paper's sec. 4, named after its study.

A builder takes the report's ``Context`` and returns the section's rows (the paper's printed numbers
against ours) and findings (one per figure, measured on our solutions).
"""

from __future__ import annotations

from fe_strategy.report.sections.energy_sweep import section_4_2
from fe_strategy.report.sections.gen2_gen3 import section_4_4
from fe_strategy.report.sections.references import section_4_1
from fe_strategy.report.sections.resistance import section_4_3_3
from fe_strategy.report.sections.soc_cases import section_4_3_1
from fe_strategy.report.sections.thermal_caps import section_4_3_2

BUILDERS_BY_SECTION = {"4.1": section_4_1, "4.2": section_4_2, "4.3.1": section_4_3_1, "4.3.2": section_4_3_2,
                       "4.3.3": section_4_3_3, "4.4": section_4_4}
