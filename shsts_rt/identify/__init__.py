"""``shsts-rt identify``: fit each channel's model (``control.<fuel|air>.model``) and the Levinson AR
coefficients from recorded data (historian, HIL trend.csv) or a live commissioning test, and write them
as configuration (docs/identify.md)."""
