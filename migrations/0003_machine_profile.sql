-- Every pass records the machine profile its controllers ran with (issue 12): "thesis"
-- (Tables 3.1, 4.1, 4.2) or the path of the TOML profile the service was started with.
-- Passes stored before profiles existed ran with the thesis's parameters.
ALTER TABLE passes ADD COLUMN machine_profile TEXT NOT NULL DEFAULT 'thesis';
