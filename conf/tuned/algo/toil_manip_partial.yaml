# TOIL's own keys of the partially observable hand's default (conf/tuned/manip_partial.yaml): under
# disturbances (`${when_disturbed:ON,OFF}`, domain.disturbance.level > 0) a start rating of 200
# fresh tasks disturbed at level 1.5.
start_rating:
  tasks: ${when_disturbed:200,0}
  level: 1.5
