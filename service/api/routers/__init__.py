"""One router per resource: positions, vessels, forecasts, health."""
