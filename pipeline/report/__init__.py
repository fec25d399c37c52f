"""The report: plots, headless grasp renders and one self-contained HTML page."""
