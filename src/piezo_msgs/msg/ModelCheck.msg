# A model check's verdict (the ident node's CheckModel action; latched on /piezo/model_check): has
# the stage's first mode moved since model_version was identified, and do the closed loops still
# tolerate the shift. The loop node refuses a controller whose loop does not (within false) for as
# long as it runs that model version (RunExperiment ignore_model_check overrides). A loop node with
# require_model_check closes a loop only on a model version that has a verdict.
builtin_interfaces/Time stamp
uint32 model_version          # the model checked
float64 f_model_hz            # its first mode, Hz
float64 f_measured_hz         # the first mode measured now (open loop), Hz
float64 zeta_measured
float64 shift_pct             # f_measured / f_model - 1, %
uint32 order                  # of the fitted model
string[] controllers          # the closed loops checked: pi_notch, composite, composite_tuned, composite_quiet
bool[] within                 # per controller: its loop tolerates the shift
string[] tolerance            # per controller: the first-mode shift its loop tolerates, as text
string[] warnings
string basis                  # "check": measured by the model check (open loop); "identification": the
                              # model's own identification measured it (shift 0); "" is read as "check"
