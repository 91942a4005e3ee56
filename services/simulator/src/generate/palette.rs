//! Base colours per category, varied a little per instance so neighbours are told apart.

use domain::{Category, RoomType};

/// The base colour of a category (walls take their room's tint).
pub fn base_color(category: Category, room: RoomType) -> [u8; 3] {
    use Category::*;
    match category {
        Floor => match room {
            RoomType::Kitchen => [176, 170, 160],
            RoomType::Bathroom => [205, 210, 214],
            _ => [150, 108, 72],
        },
        Wall => match room {
            RoomType::Kitchen => [236, 228, 204],
            RoomType::LivingRoom => [214, 224, 230],
            RoomType::Bedroom => [226, 214, 230],
            RoomType::Bathroom => [200, 226, 222],
        },
        Ceiling => [245, 245, 240],
        Door => [120, 80, 50],
        Window => [150, 200, 235],
        CounterTop => [70, 70, 75],
        Cabinet => [190, 150, 100],
        Oven => [60, 60, 64],
        StoveBurner => [25, 25, 25],
        Fridge => [225, 228, 232],
        Sink => [150, 160, 170],
        DiningTable | CoffeeTable | SideTable | Desk | Dresser | TVStand | Shelf => [135, 92, 55],
        Sofa => [70, 95, 140],
        ArmChair => [140, 60, 55],
        Chair => [165, 120, 70],
        Bed => [235, 232, 222],
        Pillow => [250, 250, 250],
        Toilet | Bathtub => [248, 248, 250],
        Mirror => [185, 215, 230],
        Towel => [80, 160, 190],
        Television => [20, 22, 26],
        Microwave => [40, 40, 45],
        CoffeeMachine => [30, 30, 30],
        Toaster => [200, 200, 205],
        Kettle => [190, 40, 40],
        Pan => [45, 45, 50],
        Pot => [140, 140, 150],
        Bowl => [230, 220, 140],
        Plate => [245, 245, 245],
        Mug => [60, 120, 200],
        Apple => [200, 30, 30],
        Vase => [90, 160, 120],
        GarbageCan => [90, 110, 90],
        LightSwitch => [250, 250, 245],
        Book => [170, 50, 60],
        Laptop => [120, 125, 135],
        CellPhone => [15, 15, 20],
        RemoteControl => [35, 35, 40],
        AlarmClock => [230, 120, 40],
        DeskLamp => [240, 200, 80],
        FloorLamp => [230, 210, 160],
        HousePlant => [60, 140, 60],
        Painting => [180, 90, 140],
        SoapBottle => [120, 200, 220],
        ToiletPaper => [252, 252, 252],
        Statue => [180, 170, 150],
    }
}

/// The colour of instance `id`: its category's base, brightened or darkened by up to 10%.
pub fn object_color(category: Category, room: RoomType, id: u32) -> [u8; 3] {
    let base = base_color(category, room);
    if category.is_structure() {
        return base;
    }
    let h = id.wrapping_mul(2_654_435_761) >> 24; // 0..=255
    let f = 0.9 + 0.2 * (h as f32 / 255.0);
    base.map(|c| (c as f32 * f).clamp(0.0, 255.0) as u8)
}
