-- A webhook disabled after repeated failure is an alarm-journal event (docs/WEBHOOKS.md):
-- `webhook_disabled`, journalled in the site of the delivery that failed, with no defect.
ALTER TABLE alarm_journal DROP CONSTRAINT alarm_journal_event_check;
ALTER TABLE alarm_journal ADD CONSTRAINT alarm_journal_event_check
    CHECK (event IN ('raised', 'updated', 'escalated', 'cleared', 'merged', 'webhook_disabled'));
