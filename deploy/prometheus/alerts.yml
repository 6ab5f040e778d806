# Prometheus alert rules for the rock-breaker edge service (metrics in docs/operations.md).
# Check: promtool check rules deploy/prometheus/alerts.yml
groups:
  - name: rockbreaker-edge
    rules:
      - alert: RockbreakerDown
        expr: up{job="rockbreaker"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Edge service {{ $labels.instance }} is not scraped"
          description: "No metrics for 1 minute: the service or the breaker PC is down."

      - alert: RockbreakerSensorDown
        expr: rockbreaker_sensor_up == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Sensor {{ $labels.sensor }} delivers no frames"
          description: >-
            Sensor {{ $labels.sensor }} on {{ $labels.instance }} has been down for 1 minute;
            the service runs DEGRADED on the other sensor (FAULT if both are down).
            Check the GigE cable, PoE and `edge devices`.

      - alert: RockbreakerFault
        expr: rockbreaker_state{state="FAULT"} == 1
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Edge service {{ $labels.instance }} in FAULT: no break targets"
          description: "Both sensors lost, a hung stage, or a boom link fault for 1 minute."

      - alert: RockbreakerDustBlind
        expr: rockbreaker_state{state="BLIND"} == 1
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Edge service {{ $labels.instance }} is BLIND from dust"
          description: >-
            The dust index is above health.dust_blind on every live sensor for 2 minutes;
            no targets are sent. Check dust suppression (water sprays) and the lens windows.

      - alert: RockbreakerFrameDrops
        expr: |
          sum by (instance, sensor) (rate(rockbreaker_frames_dropped_total[5m]))
            / clamp_min(sum by (instance, sensor) (rate(rockbreaker_frames_total[5m])), 1e-9)
            > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Sensor {{ $labels.sensor }} loses {{ $value | humanizePercentage }} of frames"
          description: >-
            More than 5% of frames dropped for 10 minutes; see
            rockbreaker_frames_dropped_total by reason (timeout/incomplete/sequence_gap: link
            or camera; sync_miss: pairing; queue_overflow/stale: CPU too slow).

      - alert: RockbreakerNoPlanForLong
        expr: |
          (
            time() - (
              rockbreaker_last_plan_timestamp_seconds > rockbreaker_start_timestamp_seconds
              or rockbreaker_start_timestamp_seconds
            ) > 1800
          )
          and on (instance) rockbreaker_state{state=~"OK|DEGRADED"} == 1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "No plan sent by {{ $labels.instance }} for 30 minutes while it can see"
          description: >-
            The service is OK or DEGRADED but has sent no break plan for 30 minutes: the
            boom may never report ready, or segmentation finds no oversize rocks.

      - alert: RockbreakerStageHung
        expr: increase(rockbreaker_stage_stalls_total[10m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "Stage {{ $labels.stage }} hung on {{ $labels.instance }}"
          description: "A stage stopped making progress; watchdog pings stopped (restart due)."

      - alert: RockbreakerWatchdogRestarts
        expr: changes(rockbreaker_start_timestamp_seconds[1h]) > 2
        labels:
          severity: critical
        annotations:
          summary: "Edge service {{ $labels.instance }} restarted {{ $value }} times in 1 h"
          description: >-
            systemd restarts the service (watchdog or crash); see
            `journalctl -u rockbreaker-edge` for the stage that hung.
