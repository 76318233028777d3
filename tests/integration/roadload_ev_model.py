from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class roadload_ev(Fmi2Slave):
    """Road-load EV: battery energy = wheel energy / efficiency when driving, partial regen.

    Written for tests/integration/test_external_fmu.py. Speed reference in km/h, battery
    energy in Wh, the inertia force from the acceleration input (m/s^2).
    """

    author = "test"
    description = "road-load EV for the energy-stage test"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.mass_kg = 1800.0
        self.cda_m2 = 0.7
        self.crr = 0.01
        self.eff = 0.9
        self.regen = 0.6
        self.v_ref = 0.0
        self.a_ref = 0.0
        self.e_batt = 0.0
        self.v_prev = 0.0
        self.register_variable(Real("mass_kg", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Real("v_ref", causality=Fmi2Causality.input))
        self.register_variable(Real("a_ref", causality=Fmi2Causality.input))
        self.register_variable(Real("e_batt", causality=Fmi2Causality.output))

    def exit_initialization_mode(self):
        self.v_prev = self.v_ref / 3.6
        self.e_batt = 0.0

    def do_step(self, current_time, step_size):
        v1 = self.v_ref / 3.6
        v0 = self.v_prev
        vm = 0.5 * (v0 + v1)
        f = self.mass_kg * self.a_ref + 0.5 * 1.2 * self.cda_m2 * vm * vm
        if vm > 0:
            f += self.mass_kg * 9.81 * self.crr
        p = f * vm
        p_batt = p / self.eff if p > 0 else p * self.eff * self.regen
        self.e_batt += p_batt * step_size / 3600.0
        self.v_prev = v1
        return True
