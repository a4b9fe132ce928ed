-- The request's own path beside its route's pattern: `DELETE /api/v1/tokens/7`, not
-- only `/api/v1/tokens/{id}`, so the audit log says which token, pass or trench. Rows
-- written before it (and those of the command line's `excavator token`) have none.
ALTER TABLE audit ADD COLUMN path TEXT;
