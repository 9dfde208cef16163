"""jinja2 templates and the builders of HTML reports and their plots."""
