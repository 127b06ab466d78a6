"""What a run measured, and its views: metrics and summary.json, figures, report, the comparison study."""
