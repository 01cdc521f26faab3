"""The emulated PX4's own parameters; the PARAM protocol itself is :mod:`mavlink_bridge.params`.

* :class:`AutopilotParams` — the PX4 parameters the emulated autopilot itself uses, with PX4's
  names, units and (multicopter) defaults. Controller gains stay in their own groups
  (``companion.control.pid.PidGains`` declares the ``MPC_*``/``MC_*`` loop gains and limits).
* :class:`ParamTable`, :class:`ParamServer` and the byte-wise wire helpers moved to
  :mod:`mavlink_bridge.params` (the companion serves its gains with them and must not import
  the plant); they are re-exported here so existing imports keep working.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.params import ParamGroup, param
from mavlink_bridge.params import (
    HAS_PARAM_ERROR,
    INT32_MAX,
    INT32_MIN,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamEntry,
    ParamResult,
    ParamServer,
    ParamTable,
    decode_param_bytes,
    decode_param_value,
    encode_param_bytes,
    param_name,
    param_set_message,
    param_value_field,
    param_value_message,
)

__all__ = [
    "HAS_PARAM_ERROR", "INT32_MAX", "INT32_MIN", "MAV_PARAM_TYPE_INT32", "MAV_PARAM_TYPE_REAL32",
    "AutopilotParams", "ParamEntry", "ParamResult", "ParamServer", "ParamTable",
    "decode_param_bytes", "decode_param_value", "encode_param_bytes", "param_name",
    "param_set_message", "param_value_field", "param_value_message",
]


@dataclass(frozen=True)
class AutopilotParams(ParamGroup):
    """Parameters of the emulated PX4 autopilot (mission, RTL, failsafes, battery, identity).

    Names, units and enum values follow PX4 (v1.14/main ``*_params.c``); defaults are PX4's
    multicopter defaults (``rc.mc_defaults`` overrides NAV_ACC_RAD 2, RTL_RETURN_ALT 30,
    RTL_DESCEND_ALT 10, RTL_LAND_DELAY 0) and SITL values (``rcS``: BAT1_N_CELLS 4, simulated
    sensor ids). Where PX4 gives no upper bound one is chosen (marked *ours*). Enums:

    * COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Stabilized (Manual before v1.14), 3 Return,
      4 Land, 5 Hold, 6 Terminate, 7 Disarm. 0–2 need RC, which the emulation never has:
      as PX4 since PR #26289 (backported, #26391) the manual-control-loss failsafe
      NAV_RCL_ACT takes over, after COM_FAIL_ACT_T in Hold. 3–5 act at once (PX4's
      offboard mode fallback allows immediate user takeover, so no delay).
    * COM_FAIL_ACT_T: PX4 v1.14's failsafe delay (s): a failsafe whose action is Return or
      Land enters Hold first and acts after the delay, unless a mode command takes over
      (cancels it). Applies to the manual-control loss above, GF_ACTION 3/5 and the battery
      failsafe; not to Warning, Hold, Disarm, Terminate.
    * NAV_RCL_ACT: 0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm. Default
      **3 Land, not PX4's 2 Return** (ours): the defaults then give offboard loss →
      Hold COM_FAIL_ACT_T → Land where it is; Return would climb to RTL_RETURN_ALT (30 m)
      next to the structure being cleaned and cross it on the way home.
    * NAV_DLL_ACT: 0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm.
    * COM_LOW_BAT_ACT: 0 Warning, 2 Land, 3 Return at critical / Land at emergency level.
    * GF_ACTION: 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate, 5 Land.
    * SYS_HITL: −1 external HITL, 0 off, 1 HITL, 2 SIH.
    """

    # -- mission / navigation ------------------------------------------------------------
    takeoff_alt_m: float = param("MIS_TAKEOFF_ALT", 2.5, 0.0, 500.0, "m",
                                 "take-off altitude above home when NAV_TAKEOFF gives none")
    dist_1wp_m: float = param("MIS_DIST_1WP", 10000.0, -1.0, 100000.0, "m",
                              "max distance home → first waypoint (warning); ≤ 0 disables")
    acc_rad_m: float = param("NAV_ACC_RAD", 2.0, 0.05, 200.0, "m",
                             "default waypoint acceptance radius (item param2 overrides)")
    xy_cruise_m_s: float = param("MPC_XY_CRUISE", 5.0, 3.0, 20.0, "m/s",
                                 "horizontal speed in missions, RTL and goto")
    z_v_auto_up_m_s: float = param("MPC_Z_V_AUTO_UP", 3.0, 0.5, 8.0, "m/s",
                                   "climb speed in autonomous modes")
    z_v_auto_dn_m_s: float = param("MPC_Z_V_AUTO_DN", 1.5, 0.5, 4.0, "m/s",
                                   "descent speed in autonomous modes")
    tko_speed_m_s: float = param("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "m/s", "take-off climb speed")
    land_speed_m_s: float = param("MPC_LAND_SPEED", 0.7, 0.6, 5.0, "m/s",
                                  "final landing descent speed (max ours)")
    thr_hover: float = param("MPC_THR_HOVER", 0.45, 0.1, 0.8, "norm",
                             "hover thrust fraction (PX4 0.5; octo_x 1.37 N / 3.01 N ≈ 0.45)")
    # -- return mode ---------------------------------------------------------------------
    rtl_return_alt_m: float = param("RTL_RETURN_ALT", 30.0, 0.0, 150.0, "m",
                                    "min altitude above home for the return flight")
    rtl_descend_alt_m: float = param("RTL_DESCEND_ALT", 10.0, 0.0, 100.0, "m",
                                     "loiter altitude above home before landing")
    rtl_land_delay_s: float = param("RTL_LAND_DELAY", 0.0, -1.0, 300.0, "s",
                                    "wait at RTL_DESCEND_ALT before landing; −1 = loiter")
    # -- commander / failsafes -----------------------------------------------------------
    of_loss_t_s: float = param("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s",
                               "offboard setpoint timeout before COM_OBL_RC_ACT")
    obl_rc_act: int = param("COM_OBL_RC_ACT", 0, 0, 7, "",
                            "offboard-loss action (0 Position … 5 Hold, see class doc)",
                            is_int=True)
    fail_act_t_s: float = param("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "s",
                                "Hold this long before a failsafe's Return/Land; ≤ 0.1 = at once")
    rcl_act: int = param("NAV_RCL_ACT", 3, 0, 6, "",
                         "manual-control-loss action (0 Disabled, 1 Hold, 2 Return, 3 Land, "
                         "5 Terminate, 6 Disarm); PX4 default 2, ours 3", is_int=True)
    dl_loss_t_s: int = param("COM_DL_LOSS_T", 10, 5, 300, "s",
                             "GCS link-loss timeout before NAV_DLL_ACT", is_int=True)
    dll_act: int = param("NAV_DLL_ACT", 0, 0, 6, "",
                         "GCS link-loss action (0 Disabled, 1 Hold, 2 Return, 3 Land)",
                         is_int=True)
    disarm_land_s: float = param("COM_DISARM_LAND", 2.0, -1.0, 600.0, "s",
                                 "auto-disarm delay after landing; ≤ 0 disables (max ours)")
    disarm_prflt_s: float = param("COM_DISARM_PRFLT", 10.0, -1.0, 600.0, "s",
                                  "auto-disarm if no take-off after arming; ≤ 0 disables")
    low_bat_act: int = param("COM_LOW_BAT_ACT", 0, 0, 3, "",
                             "battery failsafe (0 Warning, 2 Land, 3 Return then Land)",
                             is_int=True)
    # -- geofence ------------------------------------------------------------------------
    gf_action: int = param("GF_ACTION", 2, 0, 5, "",
                           "geofence breach action (0 None … 5 Land, see class doc)",
                           is_int=True)
    gf_max_hor_dist_m: float = param("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "m",
                                     "max horizontal distance from home; 0 = off")
    gf_max_ver_dist_m: float = param("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m",
                                     "max height above home; 0 = off")
    # -- battery (simple model) ----------------------------------------------------------
    bat_n_cells: int = param("BAT1_N_CELLS", 4, 1, 16, "",
                             "battery cells in series (PX4 SITL sets 4)", is_int=True)
    bat_capacity_mah: float = param("BAT1_CAPACITY", 5000.0, -1.0, 100000.0, "mAh",
                                    "battery capacity; −1 = unknown (PX4 default −1)")
    bat_v_charged_v: float = param("BAT1_V_CHARGED", 4.05, 3.5, 4.5, "V",
                                   "cell voltage considered full (bounds ours)")
    bat_v_empty_v: float = param("BAT1_V_EMPTY", 3.6, 2.5, 4.0, "V",
                                 "cell voltage considered empty (bounds ours)")
    bat_low_thr: float = param("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm",
                               "remaining fraction reported as low")
    bat_crit_thr: float = param("BAT_CRIT_THR", 0.07, 0.05, 0.5, "norm",
                                "remaining fraction reported as critical (failsafe)")
    bat_emergen_thr: float = param("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, "norm",
                                   "remaining fraction reported as emergency (land)")
    # -- identity, read by ground stations at connect --------------------------------------
    sys_id: int = param("MAV_SYS_ID", 1, 1, 250, "",
                        "MAVLink system id (takes effect at restart)", is_int=True)
    comp_id: int = param("MAV_COMP_ID", 1, 1, 250, "",
                         "MAVLink component id; MAVSDK needs 1 (takes effect at restart)",
                         is_int=True)
    sys_autostart: int = param("SYS_AUTOSTART", 8001, 0, 9_999_999, "",
                               "airframe id shown by QGC (8001 = PX4 Generic Octocopter X)",
                               is_int=True)
    sys_hitl: int = param("SYS_HITL", 0, -1, 2, "", "HITL mode (0 = off)", is_int=True)
    cal_acc0_id: int = param("CAL_ACC0_ID", 1310988, 0, INT32_MAX, "",
                             "accelerometer 0 device id (PX4 SITL value; 0 = uncalibrated)",
                             is_int=True)
    cal_gyro0_id: int = param("CAL_GYRO0_ID", 1310988, 0, INT32_MAX, "",
                              "gyro 0 device id (PX4 SITL value; 0 = uncalibrated)",
                              is_int=True)
    cal_mag0_id: int = param("CAL_MAG0_ID", 197388, 0, INT32_MAX, "",
                             "magnetometer 0 device id (PX4 SITL value; 0 = uncalibrated)",
                             is_int=True)
