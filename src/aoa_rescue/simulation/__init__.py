"""What stands in for the field when there is none: the fake autopilot (``autopilot``), a fleet of fakes and
onboard agents for ``--simulate`` (``fleet``), and reports made without a flight for tests and benchmarks
(``synthetic``). The ground service never imports this package; it is handed a fleet."""
