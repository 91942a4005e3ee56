//! Loaded scenes with their lazily computed oracle tables, shared across sessions.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use domain::{Category, Pose, ServiceError};

use crate::oracle::{DistanceField, VisibilityTable};
use crate::world::{State, World};

/// A built scene: its world plus the oracle tables, computed on first use.
pub struct Scene {
    pub world: World,
    /// Dense number of the scene within this process (keys the observation cache).
    pub key: u32,
    visibility: OnceLock<VisibilityTable>,
    fields: Mutex<HashMap<Category, Arc<DistanceField>>>,
}

impl Scene {
    /// Generates and builds the scene called `name`.
    pub fn load(name: &str, key: u32) -> Result<Scene, ServiceError> {
        let spec = crate::generate(name)?;
        Ok(Scene { world: World::build(spec), key, visibility: OnceLock::new(), fields: Mutex::new(HashMap::new()) })
    }

    pub fn name(&self) -> &str {
        &self.world.spec.name
    }

    /// Visible sets of every state (computed once, ~0.1 s for an apartment).
    pub fn visibility(&self) -> &VisibilityTable {
        self.visibility.get_or_init(|| VisibilityTable::compute(&self.world))
    }

    /// The distance field to `category`'s success states.
    pub fn field(&self, category: Category) -> Arc<DistanceField> {
        if let Some(f) = self.fields.lock().expect("field lock").get(&category) {
            return f.clone();
        }
        let f = Arc::new(DistanceField::compute(&self.world, self.visibility(), category));
        self.fields.lock().expect("field lock").entry(category).or_insert(f).clone()
    }

    /// The state of a pose, rejecting poses off the grid, outside the scene or in furniture.
    pub fn state(&self, pose: &Pose) -> Result<State, ServiceError> {
        pose.validate()?;
        let (i, j) = pose.grid();
        let cell = self.world.grid.cell_at(i, j).ok_or_else(|| {
            ServiceError::invalid("pose", format!("({:.2}, {:.2}) is not a free position in {}", pose.x, pose.z, self.name()))
        })?;
        Ok(State { cell, yaw: pose.yaw_index() as u8, pitch: pose.pitch_index() as u8 })
    }
}

/// Every scene loaded so far, by name; each is built once, even under concurrent requests.
#[derive(Default)]
pub struct SceneStore {
    scenes: Mutex<HashMap<String, Arc<OnceLock<Arc<Scene>>>>>,
}

impl SceneStore {
    pub fn new() -> Self {
        Self::default()
    }

    /// The scene called `name`, building it on first use.
    pub fn get(&self, name: &str) -> Result<Arc<Scene>, ServiceError> {
        crate::parse_scene(name)?;
        let (slot, key) = {
            let mut map = self.scenes.lock().expect("scene store lock");
            let key = map.len() as u32;
            (map.entry(name.to_string()).or_default().clone(), key)
        };
        if let Some(s) = slot.get() {
            return Ok(s.clone());
        }
        let scene = Arc::new(Scene::load(name, key)?);
        Ok(slot.get_or_init(|| scene).clone())
    }
}
