"""Named indices into the plant's flat float64 arrays.

State ``x`` (integrated by RK4), inputs ``u`` (held constant over a step),
parameters ``p`` (fixed for a run) and outputs ``y`` (algebraic, recomputed from
``x`` and ``u``). All values in SI units: V, A, ohm, F, s, rad, rad/s, m, m/s, kg, N, N*m, W, J.
"""

# ---- state x -------------------------------------------------------------------------------
X_SOC = 0  # state of charge, fraction 0..1
X_VTS = 1  # pack short-time-constant RC voltage, V (= N_series * cell V_ts)
X_VTL = 2  # pack long-time-constant RC voltage, V
X_IM = 3  # motor armature current, A (positive = motoring forward)
X_OMEGA = 4  # motor shaft speed, rad/s
X_POS = 5  # vehicle position along the road, m
X_ELEV = 6  # vehicle elevation, m
X_ZSPD = 7  # speed-mode PI integrator, A
X_E_PACK = 8  # energy out of the pack terminals, J (integral of V_t * I_p)
X_E_CU = 9  # motor copper loss, J
X_E_CONV = 10  # converter loss, J
X_E_BRAKE = 11  # friction-brake dissipation, J
X_E_RES = 12  # rolling resistance + aerodynamic drag dissipation, J
X_E_BATT = 13  # pack internal loss: R_s I^2 + V_ts^2/R_ts + V_tl^2/R_tl, J
X_E_CHEM = 14  # chemical energy out of the capacity circuit, integral of V_oc * I_p, J
X_E_CVAR = 15  # integral of 1/2 (dC/dt) V^2 over both RC pairs (capacitance follows SOC), J
NX = 16
#: The right-hand side reads only x[0:NX_READ] (SOC .. position); the rest (elevation, the
#: speed-loop integrator and the energy accounts) are integrated but never read back in a
#: stage, so RK4 forms stage states for these first NX_READ entries only.
NX_READ = 6

STATE_NAMES = (
    "soc", "v_ts_v", "v_tl_v", "motor_current_a", "motor_speed_rad_s", "position_m",
    "elevation_m", "speed_loop_integrator_a", "e_pack_j", "e_copper_j", "e_converter_j",
    "e_brake_j", "e_resist_j", "e_battery_loss_j", "e_chemical_j", "e_cap_var_j",
)

# ---- inputs u ------------------------------------------------------------------------------
U_MODE = 0  # MODE_* below
U_TORQUE = 1  # torque request at the motor shaft, N*m (torque mode)
U_SPEED = 2  # motor speed request, rad/s (speed mode)
U_BRAKE_BLEND = 3  # 1: negative torque the motor cannot give goes to the friction brake
U_GRADE = 4  # grade override, rad; NaN = use the terrain table
U_PACK_CURRENT = 5  # pack current demand, A (battery-only mode), positive = discharge
NU = 6

MODE_OFF = 0.0
MODE_TORQUE = 1.0
MODE_SPEED = 2.0
MODE_PACK_CURRENT = 3.0

# ---- parameters p --------------------------------------------------------------------------
P_NS = 0  # cells in series (groups)
P_NP = 1  # cells in parallel per group
P_CAP_AS = 2  # cell capacity, A*s (3600 * Ah)
P_SOC_MIN = 3  # SOC guard window, fraction
P_SOC_MAX = 4
P_VCELL_MIN = 5  # cell voltage limits, V (rating limit)
P_VCELL_MAX = 6
P_IDIS_MAX = 7  # pack max discharge current, A (rating limit)
P_ICHG_MAX = 8  # pack max charge current, A, magnitude (rating limit)
P_LIMITS_ON = 9  # 1: enforce rating limits (pack, converter, motor); 0: paper's ideal parts
P_CONV_A = 10  # converter loss = a + b*|I_m| + c*I_m^2: a in W
P_CONV_B = 11  # W/A
P_CONV_C = 12  # W/A^2
P_CONV_IMAX = 13  # converter pack-side current limit, A (rating limit)
P_CONV_PMAX = 14  # converter pack-side power limit, W (rating limit)
P_RA = 15  # armature resistance, ohm
P_LA = 16  # armature inductance, H
P_JA = 17  # rotor inertia, kg*m^2
P_K = 18  # motor constant, V*s/rad = N*m/A (model.md: (V_nom - R_a I_nom)/omega_nom)
P_IPEAK = 19  # motor peak current, A (rating limit)
P_PPEAK = 20  # motor peak mechanical power, W (rating limit)
P_TAU_I = 21  # closed current-loop time constant, s
P_SPD_KP = 22  # speed loop proportional gain, A/(rad/s)
P_SPD_KI = 23  # speed loop integral gain, A/rad
P_MASS = 24  # vehicle mass, kg
P_RADIUS = 25  # tyre rolling radius, m
P_GEAR = 26  # gear ratio motor:wheel
P_G = 27  # gravitational acceleration, m/s^2
P_CRR = 28  # rolling-resistance coefficient, -
P_CDA = 29  # drag coefficient times frontal area, m^2
P_RHO_AIR = 30  # air density, kg/m^3
P_V_EPS = 31  # speed that smooths sign(v) in friction forces, m/s
P_BRAKE_MAX = 32  # friction-brake force limit at the wheels, N
P_GRADE_BY_DIST = 33  # 1: terrain table indexed by position (m), 0: by time (s)
# plant faults (docs/faults.md): 0 is "no fault" for each, so a zeroed p is a healthy plant
P_CONTACTOR_OPEN = 34  # 1: the main contactor is open, the pack current is 0
P_CAP_FADE = 35  # capacity lost, fraction of the pack's capacity (weak cell string)
P_R_RISE = 36  # series resistance added, fraction of the pack's R_s (weak cell string)
P_IM_CAP = 37  # motor current cap, A (derated motor); 0: none
P_IP_CAP = 38  # converter pack-side current cap, A (derated converter); 0: none
P_BRAKE_STUCK = 39  # friction-brake force of a stuck brake, N (opposing motion); 0: none
NP = 40

# ---- outputs y -----------------------------------------------------------------------------
Y_PACK_V = 0  # pack terminal voltage, V
Y_PACK_I = 1  # pack current, A, positive = discharge
Y_MOTOR_V = 2  # motor terminal voltage, V
Y_MOTOR_I = 3  # motor current, A
Y_OMEGA = 4  # motor speed, rad/s
Y_TORQUE = 5  # motor electromagnetic torque k*I, N*m
Y_SPEED = 6  # vehicle speed, m/s
Y_GRADE = 7  # road grade angle, rad
Y_I_REF = 8  # motor current reference after limits, A
Y_FLAGS = 9  # FLAG_* bits, as float
Y_IDIS_LIM = 10  # pack discharge current available now, A (>= 0)
Y_ICHG_LIM = 11  # pack charge current accepted now, A (>= 0, magnitude)
Y_BRAKE_F = 12  # friction-brake force at the wheels, N (>= 0, opposing motion)
Y_P_PACK = 13  # power asked of the pack by the converter, W
Y_VOC = 14  # pack open-circuit voltage, V
Y_VCELL = 15  # cell terminal voltage, V
Y_P_CONV = 16  # converter loss, W
Y_E_CAP = 17  # energy in the two RC capacitors, 1/2 C V^2, J
NY = 18

# ---- flags (bits of y[Y_FLAGS]) ------------------------------------------------------------
FLAG_SOC_LOW = 1  # SOC at its lower guard: no discharge
FLAG_SOC_HIGH = 2  # SOC at its upper guard: no charge
FLAG_VCELL_LOW = 4  # discharge limited by the cell minimum voltage
FLAG_VCELL_HIGH = 8  # charge limited by the cell maximum voltage
FLAG_PACK_I_LIMIT = 16  # pack current rating limit active
FLAG_POWER_LIMIT = 32  # the pack cannot deliver the power asked: current limited
FLAG_MOTOR_LIMIT = 64  # motor current or power limit active
FLAG_CONV_LIMIT = 128  # converter current or power limit active
FLAG_NONFINITE = 256  # a non-finite value was caught and the step rolled back
FLAG_CONTACTOR_OPEN = 512  # the main contactor is open (a plant fault): no pack current
FLAG_BATTERY_ANY = (FLAG_SOC_LOW | FLAG_SOC_HIGH | FLAG_VCELL_LOW | FLAG_VCELL_HIGH
                    | FLAG_PACK_I_LIMIT | FLAG_POWER_LIMIT)
