-- Admin keys (levee apikey create --admin) may read and dismiss every key's jobs; a job
-- otherwise belongs to the key that submitted it.
ALTER TABLE api_keys ADD COLUMN admin INTEGER NOT NULL DEFAULT 0;
