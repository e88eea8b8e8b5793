"""`sdmb plan`'s few lines for a person: what the profile runs and what each SDMB name means in it.

The JSON on stdout is for tools (the availability job reads it); a user who asks what a cluster profile
would train reads this instead, on stderr, so that piping the JSON still works.
"""

from __future__ import annotations

from sdmb.core.plan import Plan
from sdmb.pipeline.config import training_settings
from sdmb.reports.readings import is_reading, reading_label


def plan_summary(params: dict, profile, plan: Plan) -> str:
    methods = list(dict.fromkeys(run.method for run in plan.runs))
    seeds = sorted({run.seed for run in plan.runs})
    lines = [f"profile '{plan.profile}': {len(plan.runs)} runs = {len(plan.tasks)} tasks x {len(methods)} methods x "
             f"{len(seeds)} seeds ({', '.join(map(str, seeds))}); {len(plan.behaviour_domains)} behaviour policies, "
             f"{len(plan.generated_tasks)} generated and {len(plan.download_tasks)} downloaded datasets"
             + (f"; unavailable now: {', '.join(plan.unavailable)}" if plan.unavailable else "")]
    for method in methods:
        reading = (f": {reading_label(training_settings(params, profile, method)['model'])}"
                   if is_reading(method) else "")
        lines.append(f"  {method}{reading}")
    return "\n".join(lines)
